/** Errors of the protocol layer; each names what is wrong (docs/protocol.md). */

export class GeoCellError extends Error {
  override name = "GeoCellError";
}

export class RecordError extends Error {
  override name = "RecordError";
}

export class CoverageError extends Error {
  override name = "CoverageError";
}

export class QueryTooLarge extends Error {
  override name = "QueryTooLarge";
  constructor(message: string, readonly cellsNeeded?: number) {
    super(message);
  }
}

export class CanonicalJSONError extends Error {
  override name = "CanonicalJSONError";
}

export class KeyFormatError extends Error {
  override name = "KeyFormatError";
}

export class ValidationError extends Error {
  override name = "ValidationError";
}
