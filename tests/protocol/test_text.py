"""Names and labels refuse bidi controls and invisible characters (protocol/text.py, after UTS #39;
docs/security.md), at every model that takes one from another party: an organization's name, a token's
and a node key's label, a service's name, a waypoint's name and description."""

from __future__ import annotations

import unicodedata

import pytest
from pydantic import ValidationError

from openflame.protocol.api import NodeKeyCreate, OrgCreate, TokenCreate
from openflame.protocol.text import BIDI_CONTROL, DEFAULT_IGNORABLE, JOINERS, check_display_text, refused_character
from openflame.protocol.waypoints import WaypointIn

ALLOWED = [
    "Robotics Lab", "Musée d'Orsay", "東京大学", "Ελληνικά", "עברית ועוד", "العربية",
    "می\u200cخواهم",  # Persian with a zero-width non-joiner between two Arabic letters
    "क्\u200dष",  # a ZWJ in Devanagari
    "\u2764\ufe0f Café",  # a heart with its emoji presentation selector
    "\U0001f469\u200d\U0001f4bb lab",  # woman technologist: a ZWJ emoji sequence
]  # fmt: skip
REFUSED = {
    "\u202egro.elpmaxe": "bidirectional control U+202E",  # RIGHT-TO-LEFT OVERRIDE
    "Acme\u2066x": "bidirectional control U+2066",  # LEFT-TO-RIGHT ISOLATE
    "a\u200eb": "bidirectional control U+200E",  # LRM
    "\u061cx": "bidirectional control U+061C",  # ARABIC LETTER MARK
    "Ac\u200bme": "invisible character U+200B",  # ZERO WIDTH SPACE
    "Ac\u2060me": "invisible character U+2060",  # WORD JOINER
    "Ac\u00adme": "invisible character U+00AD",  # SOFT HYPHEN
    "\ufeffAcme": "invisible character U+FEFF",  # BYTE ORDER MARK
    "Acme\U000e0041": "invisible character U+E0041",  # TAG LATIN CAPITAL LETTER A
    "Acme\u3164": "invisible character U+3164",  # HANGUL FILLER
    "Ac\u200dme": "allowed only after a non-ASCII",  # a ZWJ between Latin letters
    "\u200cstart": "allowed only after a non-ASCII",
    "東\u200d\u200d京": "allowed only after a non-ASCII",  # two joiners in a row
    "Acme\ufe0f": "allowed only after a non-ASCII",
    "line\u2028break": "line or paragraph separator",
    "tab\tname": "control character U+0009",
    "c1\u0085": "control character U+0085",
}


@pytest.mark.parametrize("text", ALLOWED)
def test_real_names_pass(text):
    assert check_display_text(text) == text


@pytest.mark.parametrize(("text", "why"), REFUSED.items())
def test_invisible_and_reordering_characters_are_refused(text, why):
    got = refused_character(text)
    assert got is not None and why in got[1], (text, got)
    with pytest.raises(ValueError, match="must not contain"):
        check_display_text(text)


def test_every_default_ignorable_and_bidi_control_code_point_is_refused():
    """The whole of both properties (the joiners only where the exception does not apply)."""
    cps = {cp for lo, hi in DEFAULT_IGNORABLE for cp in range(lo, hi + 1)} | BIDI_CONTROL
    assert BIDI_CONTROL <= cps  # Bidi_Control lies inside Default_Ignorable_Code_Point
    for cp in cps:
        assert refused_character(f"x{chr(cp)}y") is not None, f"U+{cp:04X}"
        if cp not in JOINERS:
            assert refused_character(f"東{chr(cp)}京") is not None, f"U+{cp:04X}"
    # And everything that is a format character (Cf) in this Python's Unicode is one of them, or
    # a visible one (a prepended concatenation mark such as U+0600 draws a sign).
    visible_cf = {0x0600, 0x0601, 0x0602, 0x0603, 0x0604, 0x0605, 0x06DD, 0x070F, 0x0890, 0x0891, 0x08E2,
                  0x110BD, 0x110CD, 0xFFF9, 0xFFFA, 0xFFFB}  # fmt: skip
    visible_cf |= set(range(0x13430, 0x13456))  # Egyptian hieroglyph format controls
    for cp in range(0x110000):
        if unicodedata.category(chr(cp)) == "Cf" and cp not in visible_cf:
            assert cp in cps, f"U+{cp:04X} {unicodedata.name(chr(cp), '?')} is a format character not refused"


@pytest.mark.parametrize(
    ("model", "field", "extra"),
    [
        (OrgCreate, "name", {"slug": "acme"}),
        (TokenCreate, "label", {}),
        (NodeKeyCreate, "label", {"public_hex": "ab" * 32}),
        (WaypointIn, "name", {"position": {"x": 0, "y": 0, "z": 0}}),
        (WaypointIn, "description", {"name": "ok", "position": {"x": 0, "y": 0, "z": 0}}),
    ],
)
def test_the_models_refuse_them(model, field, extra):
    with pytest.raises(ValidationError, match="bidirectional control U\\+202E"):
        model.model_validate({**extra, field: "\u202eevil"})
    with pytest.raises(ValidationError, match="invisible character U\\+200B"):
        model.model_validate({**extra, field: "Ac\u200bme"})
    ok = model.model_validate({**extra, field: "Musée d'Orsay"})
    assert getattr(ok, field) == "Musée d'Orsay"


def test_a_service_name_from_a_node_is_refused():
    from openflame.protocol.registration import ServiceSpec

    field = ServiceSpec.model_fields["name"]
    assert any("AfterValidator" in type(m).__name__ for m in field.metadata), field.metadata
