"""Text a person reads that another party wrote (organization, service and waypoint names, token
and key labels, waypoint descriptions): which characters such text may not hold (docs/security.md
"Names and labels").

After Unicode Technical Standard #39 (Security Mechanisms, section 3.1, and its identifier
profile) and Technical Report #36, a name is refused when it holds a character that is
*invisible* or *reorders what is shown around it*:

- controls: C0, DEL and C1 (general category Cc), and the line and paragraph separators U+2028,
  U+2029 (Zl, Zp);
- every ``Bidi_Control`` character (U+061C, U+200E, U+200F, U+202A..U+202E, U+2066..U+2069): an
  override or an isolate in a name reorders the text beside it on every page and log that shows
  it (U+202E makes ``gro.elpmaxe`` read ``example.org``);
- every ``Default_Ignorable_Code_Point`` (DerivedCoreProperties.txt, Unicode 15.1; the ranges
  below): zero-width spaces and joiners, the word joiner and invisible operators, the soft hyphen,
  the Hangul fillers, the Mongolian and the other variation selectors, the byte-order mark, the
  tag characters. They draw nothing, so ``Acme`` and ``Ac\\u200bme`` look the same;
- lone surrogates (Cs), which no UTF-8 text can hold.

Two exceptions keep real names writable: U+200C ZERO WIDTH NON-JOINER and U+200D ZERO WIDTH
JOINER (Persian, the Indic scripts, emoji sequences), and U+FE0E / U+FE0F (text and emoji
presentation), each only right after a character outside ASCII and not after another of them:
so they cannot split a Latin look-alike, start or end a name, or pile up.

What this does not do: it does not refuse confusable letters from other scripts (Cyrillic ``а``
for Latin ``a``: UTS #39's mixed-script and confusable checks). That is why the explorer shows
the organization's verified domain beside every name: a look-alike name still sits beside
another domain.
"""

from __future__ import annotations

import unicodedata
from typing import Annotated

from pydantic import AfterValidator

#: Default_Ignorable_Code_Point, Unicode 15.1 (DerivedCoreProperties.txt), as inclusive ranges.
DEFAULT_IGNORABLE: tuple[tuple[int, int], ...] = (
    (0x00AD, 0x00AD), (0x034F, 0x034F), (0x061C, 0x061C), (0x115F, 0x1160), (0x17B4, 0x17B5),
    (0x180B, 0x180F), (0x200B, 0x200F), (0x202A, 0x202E), (0x2060, 0x206F), (0x3164, 0x3164),
    (0xFE00, 0xFE0F), (0xFEFF, 0xFEFF), (0xFFA0, 0xFFA0), (0xFFF0, 0xFFF8), (0x1BCA0, 0x1BCA3),
    (0x1D173, 0x1D17A), (0xE0000, 0xE0FFF),
)  # fmt: skip
#: Bidi_Control (PropList.txt): all inside DEFAULT_IGNORABLE too; named for the messages.
BIDI_CONTROL = frozenset([0x061C, 0x200E, 0x200F, *range(0x202A, 0x202F), *range(0x2066, 0x206A)])
#: Allowed right after a non-ASCII character (see the module docstring).
JOINERS = frozenset([0x200C, 0x200D, 0xFE0E, 0xFE0F])


def _ignorable(cp: int) -> bool:
    return any(lo <= cp <= hi for lo, hi in DEFAULT_IGNORABLE)


def refused_character(s: str) -> tuple[int, str] | None:
    """The first character a name may not hold, as (index, why); None when there is none."""
    prev: str | None = None
    for i, c in enumerate(s):
        cp = ord(c)
        cat = unicodedata.category(c)
        if cat == "Cc":
            return i, f"control character U+{cp:04X}"
        if cat in ("Zl", "Zp"):
            return i, f"line or paragraph separator U+{cp:04X}"
        if cat == "Cs":
            return i, f"lone surrogate U+{cp:04X}"
        if cp in BIDI_CONTROL:
            return i, f"bidirectional control U+{cp:04X} ({unicodedata.name(c, '?')})"
        if cp in JOINERS:
            if prev is None or ord(prev) < 0x80 or ord(prev) in JOINERS:
                return i, f"U+{cp:04X} ({unicodedata.name(c, '?')}) is allowed only after a non-ASCII character"
        elif _ignorable(cp):
            return i, f"invisible character U+{cp:04X} ({unicodedata.name(c, 'default ignorable')})"
        prev = c
    return None


def check_display_text(s: str, what: str = "text") -> str:
    """``s`` when it holds no refused character; ValueError saying which and where otherwise."""
    bad = refused_character(s)
    if bad is not None:
        i, why = bad
        raise ValueError(f"{what} must not contain a {why} (at character {i}; docs/security.md, names and labels)")
    return s


#: A pydantic string type for such text (the field's name is in the validation error's location).
DisplayText = Annotated[str, AfterValidator(lambda v: check_display_text(v, "text"))]
