/**
 * A 2D map (Leaflet, bundled) of coverage polygons, geohash cells and points. The tile source is
 * a setting of the part serving the page; with none the map is a plain background with the
 * shapes only, so the page loads nothing from another host.
 */
import * as L from "leaflet";
import "leaflet/dist/leaflet.css";
import { escapeHtml } from "./common.js";

export interface Tiles {
  url: string | null;
  attribution?: string;
}

export type Geometry = { type: "Polygon"; coordinates: number[][][] } | { type: "MultiPolygon"; coordinates: number[][][][] };

/** A tooltip's content: a DOM node whose text is ``text`` (never an HTML string: Leaflet writes a
 * string tooltip with innerHTML, so a name from another party would become markup). */
export function textNode(text: string, className = "of-tip"): HTMLElement {
  const el = document.createElement("span");
  el.className = className;
  el.textContent = text;
  return el;
}

export class Map2D {
  readonly map: L.Map;
  private layers = new Map<string, L.Layer>();

  constructor(el: HTMLElement, tiles: Tiles) {
    this.map = L.map(el, { zoomSnap: 0.25, attributionControl: !!tiles.url, preferCanvas: false });
    // Leaflet writes an attribution with innerHTML: the setting is shown as text.
    if (tiles.url) L.tileLayer(tiles.url, { attribution: escapeHtml(tiles.attribution ?? ""), maxZoom: 22 }).addTo(this.map);
    this.map.setView([0, 0], 2);
  }

  /** Add (or replace) a named layer. */
  put(key: string, layer: L.Layer): L.Layer {
    this.drop(key);
    this.layers.set(key, layer.addTo(this.map));
    return layer;
  }

  drop(key: string): void {
    const old = this.layers.get(key);
    if (old) {
      old.remove();
      this.layers.delete(key);
    }
  }

  dropPrefix(prefix: string): void {
    for (const k of [...this.layers.keys()]) if (k.startsWith(prefix)) this.drop(k);
  }

  polygon(key: string, geometry: Geometry, style: L.PathOptions & { className?: string }, label?: string): L.GeoJSON {
    const layer = L.geoJSON({ type: "Feature", properties: {}, geometry } as GeoJSON.Feature, { style: () => style });
    if (label !== undefined) layer.bindTooltip(textNode(label), { sticky: true });
    return this.put(key, layer) as L.GeoJSON;
  }

  rect(key: string, south: number, west: number, north: number, east: number, style: L.PathOptions, label?: string): L.Rectangle {
    const r = L.rectangle([[south, west], [north, east]], style);
    if (label !== undefined) r.bindTooltip(textNode(label));
    return this.put(key, r) as L.Rectangle;
  }

  circle(key: string, lat: number, lon: number, radiusM: number, style: L.PathOptions): L.Circle {
    return this.put(key, L.circle([lat, lon], { radius: radiusM, ...style })) as L.Circle;
  }

  dot(key: string, lat: number, lon: number, style: L.CircleMarkerOptions, label?: string): L.CircleMarker {
    const m = L.circleMarker([lat, lon], { radius: 6, ...style });
    if (label !== undefined) m.bindTooltip(textNode(label));
    return this.put(key, m) as L.CircleMarker;
  }

  /** Fit the view to the named layers (or all). */
  fit(keys?: string[], maxZoom = 21): void {
    let b: L.LatLngBounds | null = null;
    for (const [k, layer] of this.layers) {
      if (keys && !keys.includes(k)) continue;
      const lb = (layer as unknown as { getBounds?: () => L.LatLngBounds }).getBounds?.()
        ?? L.latLngBounds([(layer as L.CircleMarker).getLatLng()]);
      b = b ? b.extend(lb) : L.latLngBounds(lb.getSouthWest(), lb.getNorthEast());
    }
    if (b && b.isValid()) this.map.fitBounds(b.pad(0.15), { maxZoom });
  }
}

export { L };
