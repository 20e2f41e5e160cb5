/** The Node entry: everything of the browser entry, plus the rollback store in a file. */
export * from "./index.js";
export { FileVersionStore } from "./client/filestore.js";
