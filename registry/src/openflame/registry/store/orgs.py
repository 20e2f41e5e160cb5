"""Organizations and their API tokens."""

from __future__ import annotations

import hmac
import re
import secrets

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from ..models import ApiToken, Organization
from .base import SCOPES, SLUG_RE, Principal, RegistryError, StoreBase, hash_secret


class OrgsMixin(StoreBase):
    def create_org(self, slug: str, name: str) -> Organization:
        if not SLUG_RE.fullmatch(slug):
            raise RegistryError(422, "bad_slug", "slug must be 1-63 of [a-z0-9-], not starting or ending with '-'")
        try:
            with self._write() as s:
                org = Organization(slug=slug, name=name, created_at=self.clock())
                s.add(org)
                s.flush()
                return org
        except IntegrityError as e:
            raise RegistryError(409, "exists", f"organization {slug!r} exists") from e

    def list_orgs(self) -> list[Organization]:
        with self._read() as s:
            return list(s.scalars(select(Organization).order_by(Organization.slug)))

    def org_by_slug(self, slug: str) -> Organization:
        with self._read() as s:
            org = s.scalar(select(Organization).where(Organization.slug == slug))
        if org is None:
            raise RegistryError(404, "not_found", f"no organization {slug!r}")
        return org

    def create_token(self, org_id: int | None, scopes: set[str], label: str = "") -> tuple[str, str]:
        """A new API token: returns (token, token_id). Only the secret's hash is stored."""
        bad = set(scopes) - SCOPES
        if bad or not scopes:
            raise RegistryError(422, "bad_scope", f"scopes must be a non-empty subset of {sorted(SCOPES)}")
        if "admin" in scopes and org_id is not None:
            raise RegistryError(422, "bad_scope", "only operator tokens carry the 'admin' scope")
        token_id, secret = secrets.token_hex(8), secrets.token_urlsafe(32)
        with self._write() as s:
            s.add(
                ApiToken(
                    token_id=token_id,
                    org_id=org_id,
                    secret_hash=hash_secret(secret),
                    scopes=" ".join(sorted(scopes)),
                    label=label[:200],
                    created_at=self.clock(),
                )
            )
        return f"oft_{token_id}_{secret}", token_id

    def authenticate(self, token: str) -> Principal | None:
        m = re.fullmatch(r"oft_([0-9a-f]{16})_([A-Za-z0-9_-]{43})", token)
        if m is None:
            return None
        token_id, secret = m.groups()
        with self._read() as s:
            row = s.scalar(select(ApiToken).where(ApiToken.token_id == token_id))
        if row is None or row.revoked_at is not None:
            return None
        if not hmac.compare_digest(row.secret_hash, hash_secret(secret)):
            return None
        return Principal(token_id, row.org_id, frozenset(row.scopes.split()))

    def revoke_token(self, token_id: str, org_id: int | None) -> None:
        """Revoke a token; an organization may revoke only its own (org_id None: the operator)."""
        with self._write() as s:
            row = s.scalar(select(ApiToken).where(ApiToken.token_id == token_id))
            if row is None or (org_id is not None and row.org_id != org_id):
                raise RegistryError(404, "not_found", f"no token {token_id!r}")
            row.revoked_at = row.revoked_at or self.clock()

    def list_tokens(self, org_id: int | None) -> list[ApiToken]:
        with self._read() as s:
            q = select(ApiToken).order_by(ApiToken.created_at)
            q = q.where(ApiToken.org_id == org_id) if org_id is not None else q
            return list(s.scalars(q))
