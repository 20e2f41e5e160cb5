"""Node keys an organization enrolls, and the nonces of node-signed requests (replay)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError

from openflame.protocol.keys import KeyFormatError, PublicKey

from ..models import NodeKey, Nonce
from .base import RegistryError, StoreBase


class NodeKeysMixin(StoreBase):
    def enroll_key(self, org_id: int, public_hex: str, label: str = "") -> str:
        try:
            key = PublicKey(public_hex.lower())
        except KeyFormatError as e:
            raise RegistryError(422, "bad_key", str(e)) from e
        try:
            with self._write() as s:
                s.add(
                    NodeKey(
                        org_id=org_id,
                        keyid=key.keyid,
                        public_hex=key.public_hex,
                        label=label[:200],
                        created_at=self.clock(),
                    )
                )
        except IntegrityError as e:
            raise RegistryError(409, "exists", f"key {key.keyid} is already enrolled") from e
        return key.keyid

    def revoke_key(self, org_id: int, keyid: str) -> int:
        """Revoke a node key. Every service bound to it loses its manifest in the same transaction
        (it leaves DNS at the next publication) until a new key is bound. Returns how many."""
        from ..models import Service

        with self._write() as s:
            row = s.scalar(select(NodeKey).where(NodeKey.keyid == keyid, NodeKey.org_id == org_id))
            if row is None:
                raise RegistryError(404, "not_found", f"no node key {keyid!r} in this organization")
            row.revoked_at = row.revoked_at or self.clock()
            bound = list(s.scalars(select(Service).where(Service.node_key_id == row.id)))
            for svc in bound:
                svc.manifest_doc, svc.manifest_sha256 = None, None
            return len(bound)

    def list_keys(self, org_id: int) -> list[NodeKey]:
        with self._read() as s:
            return list(s.scalars(select(NodeKey).where(NodeKey.org_id == org_id).order_by(NodeKey.created_at)))

    def node_key(self, keyid: str) -> NodeKey | None:
        with self._read() as s:
            row = s.scalar(select(NodeKey).where(NodeKey.keyid == keyid))
        return row if row is not None and row.revoked_at is None else None

    def nonce_seen(self, keyid: str, nonce: str, ts: datetime) -> bool:
        """Record a node request's nonce; True if it was there already (a replay)."""
        now = self.clock()
        try:
            with self._write() as s:
                s.execute(delete(Nonce).where(Nonce.seen_at < now - 4 * self.settings.clock_skew_seconds - 60))
                s.add(Nonce(keyid=keyid, nonce=nonce, seen_at=now))
            return False
        except IntegrityError:
            return True
