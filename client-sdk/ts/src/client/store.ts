/** The rollback version store in a browser: IndexedDB, one object store per registry apex
 * (``openflame-versions`` database), so rollback protection survives reloads. */
import type { VersionStore } from "../protocol/verify.js";

export class IndexedDbVersionStore implements VersionStore {
  private db: Promise<IDBDatabase>;

  constructor(readonly apex: string, readonly dbName = "openflame-versions") {
    this.db = new Promise((resolve, reject) => {
      const req = indexedDB.open(`${dbName}:${apex}`, 1);
      req.onupgradeneeded = () => req.result.createObjectStore("versions");
      req.onsuccess = () => resolve(req.result);
      req.onerror = () => reject(req.error);
    });
  }

  private async op<T>(mode: IDBTransactionMode, f: (s: IDBObjectStore) => IDBRequest): Promise<T> {
    const db = await this.db;
    return new Promise<T>((resolve, reject) => {
      const tx = db.transaction("versions", mode);
      const req = f(tx.objectStore("versions"));
      tx.oncomplete = () => resolve(req.result as T);
      tx.onerror = () => reject(tx.error);
      tx.onabort = () => reject(tx.error);
    });
  }

  async get(serviceId: string): Promise<[number, string] | null> {
    const v = await this.op<unknown>("readonly", (s) => s.get(serviceId));
    if (v === undefined) return null;
    if (!Array.isArray(v) || typeof v[0] !== "number" || typeof v[1] !== "string") {
      // refuse to start from nothing: that would silently drop rollback protection
      throw new Error(`IndexedDB version store ${this.apex}: entry for ${serviceId} is corrupt`);
    }
    return [v[0], v[1]];
  }

  async put(serviceId: string, version: number, digest: string): Promise<void> {
    await this.op("readwrite", (s) => s.put([version, digest], serviceId));
  }
}
