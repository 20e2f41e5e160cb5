/**
 * Text a person reads that another party wrote: which characters it may not hold, as
 * openflame.protocol.text does (docs/security.md "Names and labels"): controls, line and paragraph
 * separators, lone surrogates, bidirectional controls and default-ignorable code points; ZWNJ,
 * ZWJ and the two presentation selectors only right after a non-ASCII character.
 */
import { fail } from "./validate.js";

/** Default_Ignorable_Code_Point, Unicode 15.1, inclusive ranges (the same table as text.py). */
const DEFAULT_IGNORABLE: [number, number][] = [
  [0x00ad, 0x00ad], [0x034f, 0x034f], [0x061c, 0x061c], [0x115f, 0x1160], [0x17b4, 0x17b5],
  [0x180b, 0x180f], [0x200b, 0x200f], [0x202a, 0x202e], [0x2060, 0x206f], [0x3164, 0x3164],
  [0xfe00, 0xfe0f], [0xfeff, 0xfeff], [0xffa0, 0xffa0], [0xfff0, 0xfff8], [0x1bca0, 0x1bca3],
  [0x1d173, 0x1d17a], [0xe0000, 0xe0fff],
];
const BIDI_CONTROL = new Set([0x061c, 0x200e, 0x200f, 0x202a, 0x202b, 0x202c, 0x202d, 0x202e, 0x2066, 0x2067, 0x2068, 0x2069]);
const JOINERS = new Set([0x200c, 0x200d, 0xfe0e, 0xfe0f]);
const hex = (cp: number): string => cp.toString(16).toUpperCase().padStart(4, "0");

/** The first character a name may not hold, as [index, why]; null when there is none. */
export function refusedCharacter(s: string): [number, string] | null {
  let prev: number | null = null;
  let i = 0;
  for (const c of s) {
    const cp = c.codePointAt(0)!;
    if (cp < 0x20 || (cp >= 0x7f && cp < 0xa0)) return [i, `control character U+${hex(cp)}`];
    if (cp === 0x2028 || cp === 0x2029) return [i, `line or paragraph separator U+${hex(cp)}`];
    if (cp >= 0xd800 && cp <= 0xdfff) return [i, `lone surrogate U+${hex(cp)}`];
    if (BIDI_CONTROL.has(cp)) return [i, `bidirectional control U+${hex(cp)}`];
    if (JOINERS.has(cp)) {
      if (prev === null || prev < 0x80 || JOINERS.has(prev)) return [i, `U+${hex(cp)} is allowed only after a non-ASCII character`];
    } else if (DEFAULT_IGNORABLE.some(([lo, hi]) => lo <= cp && cp <= hi)) {
      return [i, `invisible character U+${hex(cp)}`];
    }
    prev = cp;
    i++;
  }
  return null;
}

/** ``s`` when it holds no refused character; a ValidationError at ``loc`` otherwise. */
export function displayText(s: string, loc: string, what = "text"): string {
  const bad = refusedCharacter(s);
  if (bad) fail(loc, `Value error, ${what} must not contain a ${bad[1]} (at character ${bad[0]}; docs/security.md, names and labels)`);
  return s;
}
