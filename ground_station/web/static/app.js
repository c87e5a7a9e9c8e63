// The operator's page: a Leaflet map of the fleet, fed by the ground station's server-sent events.
// Every UAV has one element [data-uav="<id>"] in the side panel (and its marker
// [data-uav-marker="<id>"] on the map); every alert one element [data-alert="<id>"].
"use strict";

const ACTION_COLOURS = {
  Standing: "#1f77b4", Walking: "#2ca02c", Running: "#ff7f0e", Sitting: "#9467bd", Lying: "#d62728",
};
const UNKNOWN_COLOUR = "#7f7f7f";
const UAV_COLOURS = { ok: "#0b5394", stale: "#b45f06", lost: "#990000", waiting: "#666666" };

const map = L.map("map", { zoomControl: true, attributionControl: true, maxZoom: 22 }).setView([0, 0], 2);
map.attributionControl.setPrefix('<a href="/static/vendor/leaflet/README.md">Leaflet</a> (BSD-2)');
L.control.scale({ metric: true, imperial: false, maxWidth: 160 }).addTo(map);

const North = L.Control.extend({
  options: { position: "topright" },
  onAdd() {
    const div = L.DomUtil.create("div", "north");
    div.innerHTML = '<svg width="18" height="22" viewBox="0 0 18 22"><path d="M9 0 L17 20 L9 15 L1 20 Z" fill="#1d2329"/></svg><br>N';
    div.title = "north is up";
    return div;
  },
});
new North().addTo(map);

// ---------------------------------------------------------------- base map: a file, or a metric grid

const grid = L.layerGroup();
const gridLabel = L.DomUtil.create("div", "grid-label");
const GridLabel = L.Control.extend({ options: { position: "bottomleft" }, onAdd: () => gridLabel });
new GridLabel().addTo(map);
let gridOrigin = null; // [lat, lon] the grid lines are counted from (the fleet's first position)
let gridOn = false;

function niceStep(metres) {
  const p = Math.pow(10, Math.floor(Math.log10(metres)));
  for (const m of [1, 2, 5, 10]) if (m * p >= metres) return m * p;
  return 10 * p;
}

function drawGrid() {
  if (!gridOn) return;
  grid.clearLayers();
  const b = map.getBounds();
  const c = map.getCenter();
  const origin = gridOrigin || [c.lat, c.lng];
  const mPerPx = 156543.03392 * Math.cos((c.lat * Math.PI) / 180) / Math.pow(2, map.getZoom());
  const step = niceStep(mPerPx * 90);
  const dLat = step / 111320;
  const dLon = step / (111320 * Math.max(0.01, Math.cos((origin[0] * Math.PI) / 180)));
  const style = { color: "#b8c0c8", weight: 1, interactive: false };
  const axis = { color: "#7a8590", weight: 1.5, interactive: false };
  const i0 = Math.floor((b.getSouth() - origin[0]) / dLat), i1 = Math.ceil((b.getNorth() - origin[0]) / dLat);
  const j0 = Math.floor((b.getWest() - origin[1]) / dLon), j1 = Math.ceil((b.getEast() - origin[1]) / dLon);
  if (i1 - i0 > 200 || j1 - j0 > 200) return;
  for (let i = i0; i <= i1; i++) {
    const lat = origin[0] + i * dLat;
    L.polyline([[lat, b.getWest()], [lat, b.getEast()]], i === 0 ? axis : style).addTo(grid);
  }
  for (let j = j0; j <= j1; j++) {
    const lon = origin[1] + j * dLon;
    L.polyline([[b.getSouth(), lon], [b.getNorth(), lon]], j === 0 ? axis : style).addTo(grid);
  }
  gridLabel.textContent = `grid ${step >= 1000 ? `${step / 1000} km` : `${step} m`}`;
}
map.on("moveend zoomend", drawGrid);

fetch("/api/basemap").then((r) => r.json()).then((info) => {
  if (info.kind !== "grid") gridLabel.style.display = "none";
  if (info.kind === "image") {
    L.imageOverlay(info.url, info.bounds, { attribution: "base map: local file" }).addTo(map);
    map.fitBounds(info.bounds);
  } else if (info.kind === "tiles") {
    L.tileLayer(info.url, { minZoom: info.min_zoom, maxNativeZoom: info.max_zoom, maxZoom: 22, attribution: "base map: local MBTiles" }).addTo(map);
    if (info.bounds) map.fitBounds(info.bounds);
  } else {
    gridOn = true;
    grid.addTo(map);
    drawGrid();
  }
}).catch(() => { gridOn = true; grid.addTo(map); drawGrid(); });

// ---------------------------------------------------------------- the fleet

const uavLayers = new Map(); // id -> {marker, footprint, trail}
const personLayers = new Map(); // id -> circleMarker
const seenAlerts = new Set();
let firstState = true;
let fitted = false;
let selectedPerson = null;
let lastState = null;
let updates = 0;

function fmt(v, digits, unit) {
  return v === null || v === undefined ? "—" : `${Number(v).toFixed(digits)}${unit || ""}`;
}

function esc(text) {
  return String(text).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

function uavIcon(u) {
  const colour = UAV_COLOURS[u.state] || UAV_COLOURS.waiting;
  const rot = u.heading_deg || 0;
  return L.divIcon({
    className: "uav-icon",
    iconSize: [28, 28],
    iconAnchor: [14, 14],
    html: `<div data-uav-marker="${esc(u.id)}"><svg width="28" height="28" viewBox="-14 -14 28 28">` +
      `<g transform="rotate(${rot})"><path d="M0 -13 L9 10 L0 5 L-9 10 Z" fill="${colour}" stroke="#fff" stroke-width="1.5"/></g></svg>` +
      `<span class="uav-label" style="position:absolute;left:26px;top:4px">${esc(u.id)}</span></div>`,
  });
}

function healthHtml(u) {
  const bits = [
    `<span class="${u.state === "ok" ? "" : "bad"}">${esc(u.state)}</span>`,
    `fps ${fmt(u.fps, 1)}`,
    `GPS ${u.gps_fix ? "fix" : '<span class="bad">no fix</span>'}`,
    `link ${u.link_ok === null ? "—" : u.link_ok ? "ok" : '<span class="bad">down</span>'}`,
  ];
  if (u.camera_ok === false) bits.push('<span class="bad">camera lost</span>');
  if (u.battery_pct !== null && u.battery_pct !== undefined) bits.push(`battery ${fmt(u.battery_pct, 0, " %")}`);
  bits.push(`alt ${fmt(u.alt_m, 0, " m")}`, `hdg ${fmt(u.heading_deg, 0, "°")}`, `${u.n_people} people`);
  return bits.join(" · ");
}

function renderUavs(uavs) {
  const list = document.getElementById("uavs");
  const ids = new Set(uavs.map((u) => u.id));
  for (const li of [...list.children]) if (!ids.has(li.dataset.uav)) li.remove();
  for (const u of uavs) {
    let li = list.querySelector(`[data-uav="${CSS.escape(u.id)}"]`);
    if (!li) {
      li = document.createElement("li");
      li.dataset.uav = u.id;
      li.innerHTML = '<span class="name"></span> <span class="health"></span>';
      li.addEventListener("click", () => {
        const l = uavLayers.get(u.id);
        if (l && l.marker) map.panTo(l.marker.getLatLng());
      });
      list.appendChild(li);
    }
    li.dataset.state = u.state;
    li.querySelector(".name").textContent = u.id;
    li.querySelector(".health").innerHTML = healthHtml(u);

    let l = uavLayers.get(u.id);
    if (!l) {
      l = { marker: null, footprint: null, trail: L.polyline([], { color: "#0b5394", weight: 2, opacity: 0.6, interactive: false }).addTo(map) };
      uavLayers.set(u.id, l);
    }
    l.trail.setLatLngs(u.trail);
    if (u.lat_deg !== null && u.lon_deg !== null) {
      if (!gridOrigin) { gridOrigin = [u.lat_deg, u.lon_deg]; drawGrid(); }
      if (!l.marker) {
        l.marker = L.marker([u.lat_deg, u.lon_deg], { icon: uavIcon(u), zIndexOffset: 1000 }).addTo(map);
        l.marker.bindTooltip("");
      } else {
        l.marker.setLatLng([u.lat_deg, u.lon_deg]);
        l.marker.setIcon(uavIcon(u));
      }
      l.marker.setTooltipContent(`${esc(u.id)}: ${healthHtml(u)}`);
    }
    if (u.footprint) {
      if (!l.footprint) l.footprint = L.polygon(u.footprint, { color: "#0b5394", weight: 1, fillOpacity: 0.06, interactive: false }).addTo(map);
      else l.footprint.setLatLngs(u.footprint);
      l.footprint.setStyle({ color: UAV_COLOURS[u.state] || "#0b5394" });
    }
  }
}

function personText(p) {
  const shared = p.n_uavs > 1 ? `, fused from ${p.n_uavs} UAVs` : "";
  return `${esc(p.primary || "unknown")} / ${esc(p.secondary || "unknown")}, confidence ${fmt(p.conf, 2)}` +
    `${shared}, ±${fmt(p.err_m, 1, " m")}`;
}

function renderPeople(people) {
  const ids = new Set();
  for (const p of people) {
    if (p.lat_deg === null || p.lon_deg === null) continue;
    ids.add(p.id);
    const colour = ACTION_COLOURS[p.primary] || UNKNOWN_COLOUR;
    let m = personLayers.get(p.id);
    if (!m) {
      m = L.circleMarker([p.lat_deg, p.lon_deg], { radius: 7, weight: 2, color: "#fff", fillOpacity: 0.95 }).addTo(map);
      m.bindTooltip("", { direction: "top" });
      m.on("click", () => selectPerson(m.person));
      personLayers.set(p.id, m);
    }
    m.person = p;
    m.setLatLng([p.lat_deg, p.lon_deg]);
    m.setStyle({ fillColor: colour, radius: p.n_uavs > 1 ? 9 : 7 });
    m.setTooltipContent(`person ${esc(p.id)}: ${personText(p)}`);
    const el = m.getElement();
    if (el) el.setAttribute("data-person", p.id);
  }
  for (const [id, m] of personLayers) if (!ids.has(id)) { m.remove(); personLayers.delete(id); }
}

async function selectPerson(p) {
  selectedPerson = p.id;
  document.getElementById("person-panel").hidden = false;
  document.getElementById("person-id").textContent = p.id;
  document.getElementById("person-info").textContent = `${p.primary || "unknown"} / ${p.secondary || "unknown"}, ` +
    `confidence ${fmt(p.conf, 2)}, seen by ${p.sources.map((s) => s.join("/")).join(", ")}`;
  const img = document.getElementById("crop");
  const info = document.getElementById("crop-info");
  img.removeAttribute("src");
  delete img.dataset.bytes;
  info.textContent = `asking ${p.uav} for a picture…`;
  const t0 = performance.now();
  try {
    const r = await fetch(`/api/crop/${encodeURIComponent(p.uav)}/${p.track}`, { cache: "no-store" });
    if (!r.ok) {
      const body = await r.json().catch(() => ({}));
      info.textContent = body.error || `no picture (HTTP ${r.status})`;
      return;
    }
    const blob = await r.blob();
    const ms = performance.now() - t0;
    if (selectedPerson !== p.id) return;
    img.src = URL.createObjectURL(blob);
    img.dataset.person = p.id;
    img.dataset.bytes = String(blob.size);
    img.dataset.ms = ms.toFixed(0);
    info.textContent = `from ${p.uav}, track ${p.track}: ${blob.size} bytes in ${ms.toFixed(0)} ms`;
  } catch (e) {
    info.textContent = `no picture: ${e}`;
  }
}

// ---------------------------------------------------------------- alerts

let audio = null;
function beep() {
  try {
    audio = audio || new (window.AudioContext || window.webkitAudioContext)();
    if (audio.state === "suspended") audio.resume();
    for (const [i, f] of [[0, 880], [1, 660], [2, 880]]) {
      const o = audio.createOscillator(), g = audio.createGain();
      o.frequency.value = f;
      g.gain.value = 0.2;
      o.connect(g).connect(audio.destination);
      o.start(audio.currentTime + i * 0.25);
      o.stop(audio.currentTime + i * 0.25 + 0.2);
    }
    document.body.dataset.beeps = String(Number(document.body.dataset.beeps || 0) + 1);
  } catch (e) { /* no audio device: the highlight stays */ }
}

async function acknowledge(id, button) {
  button.disabled = true;
  try {
    const r = await fetch(`/api/alerts/${encodeURIComponent(id)}/ack`, { method: "POST" });
    if (!r.ok) { button.disabled = false; button.title = `HTTP ${r.status}`; return; }
    const li = document.querySelector(`[data-alert="${CSS.escape(id)}"]`);
    if (li) { li.classList.add("acked"); li.classList.remove("new"); li.dataset.acked = "true"; }
    button.remove();
  } catch (e) {
    button.disabled = false;
  }
}

function renderAlerts(alerts) {
  const list = document.getElementById("alerts");
  const ids = new Set(alerts.map((a) => a.id));
  for (const li of [...list.children]) if (!ids.has(li.dataset.alert)) li.remove();
  let open = 0;
  let prev = null;
  for (const a of alerts) {
    if (!a.acked) open++;
    let li = list.querySelector(`[data-alert="${CSS.escape(a.id)}"]`);
    if (!li) {
      li = document.createElement("li");
      li.dataset.alert = a.id;
      li.className = a.type;
      const when = new Date(a.stamp_ms).toLocaleTimeString();
      li.innerHTML = `<span class="when">${esc(when)} · ${esc(a.type.replace("_", " "))}</span><br><span class="msg"></span>`;
      li.querySelector(".msg").textContent = a.message;
      if (a.lat_deg !== null && a.lon_deg !== null) {
        li.addEventListener("click", (ev) => { if (ev.target.tagName !== "BUTTON") map.panTo([a.lat_deg, a.lon_deg]); });
      }
      if (!a.acked) {
        const b = document.createElement("button");
        b.type = "button";
        b.textContent = "acknowledge";
        b.dataset.ack = a.id;
        b.addEventListener("click", () => acknowledge(a.id, b));
        li.prepend(b);
      }
      if (!seenAlerts.has(a.id) && !a.acked && a.type === "possible_casualty") {
        li.classList.add("new"); // highlighted until acknowledged
        if (!firstState) beep(); // a sound for one that arrives while the page is open
      }
      seenAlerts.add(a.id);
    }
    li.dataset.acked = String(a.acked);
    if (a.acked) {
      li.classList.add("acked");
      li.classList.remove("new");
      const b = li.querySelector("button");
      if (b) b.remove();
    }
    // keep the server's order (newest first)
    const want = prev ? prev.nextSibling : list.firstChild;
    if (want !== li) list.insertBefore(li, want);
    prev = li;
  }
  document.getElementById("alert-count").textContent = open ? `(${open} open)` : "";
}

// ---------------------------------------------------------------- the state stream

const zoneLayers = new Map(); // name -> polygon
function renderZones(zones) {
  for (const z of zones || []) {
    if (zoneLayers.has(z.name)) continue;
    const poly = L.polygon(z.polygon, { color: "#d68910", weight: 2, dashArray: "6 4", fillOpacity: 0.08, interactive: false }).addTo(map);
    poly.bindTooltip(`zone ${esc(z.name)}`, { permanent: true, direction: "center", className: "zone-label" });
    zoneLayers.set(z.name, poly);
  }
}

function render(state) {
  lastState = state;
  renderZones(state.zones);
  window.fleetState = state;
  const link = state.ground_station.router_link;
  const badge = document.getElementById("gs-link");
  badge.dataset.link = link;
  badge.textContent = `router link: ${link}`;
  renderUavs(state.uavs);
  renderPeople(state.people);
  renderAlerts(state.alerts);
  document.getElementById("counts").textContent = `${state.uavs.length} UAVs · ${state.people.length} people`;
  if (!fitted) {
    const pts = fleetPoints(state, false);
    if (pts.length) { map.fitBounds(L.latLngBounds(pts).pad(0.3), { maxZoom: 21 }); fitted = true; }
  }
  firstState = false;
  updates++;
  document.body.dataset.updates = String(updates);
  document.body.dataset.stateMs = String(state.now_ms);
}

// the UAVs with their footprints (and the people): what "fit fleet" shows
function fleetPoints(state, withPeople) {
  const pts = [];
  for (const u of state.uavs) {
    if (u.lat_deg !== null) pts.push([u.lat_deg, u.lon_deg]);
    if (u.footprint) pts.push(...u.footprint);
  }
  if (withPeople) for (const p of state.people) if (p.lat_deg !== null) pts.push([p.lat_deg, p.lon_deg]);
  return pts;
}

document.getElementById("fit").addEventListener("click", () => {
  if (!lastState) return;
  const pts = fleetPoints(lastState, true);
  if (pts.length) map.fitBounds(L.latLngBounds(pts).pad(0.1), { maxZoom: 21 });
});

const legend = document.getElementById("legend");
for (const [name, colour] of Object.entries(ACTION_COLOURS).concat([["unknown", UNKNOWN_COLOUR]])) {
  const li = document.createElement("li");
  li.innerHTML = `<span class="swatch" style="background:${colour}"></span>${name}`;
  legend.appendChild(li);
}

function connect() {
  const live = document.getElementById("live");
  const es = new EventSource("/api/events");
  es.onopen = () => { live.dataset.live = "yes"; live.textContent = "live"; };
  es.onmessage = (ev) => render(JSON.parse(ev.data));
  es.onerror = () => { live.dataset.live = "no"; live.textContent = "live: reconnecting"; };
}
connect();
