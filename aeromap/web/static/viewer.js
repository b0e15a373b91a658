/*
 * aeromap viewer: shows the XYZ tile layers written by aeromap in Leaflet, offline.
 *
 * The configuration comes from layers.js, a script that calls aeromapLayers({...}) (no fetch/XHR:
 * the page must work when opened from the file system). When the configuration says live: true,
 * layers.js is loaded again every POLL_MS; a higher version makes every tile layer fetch its tiles
 * again (the version goes into the tile URLs), adds the layers that appeared and removes the ones
 * that went.
 *
 * For tests: window.aeromapMap is the L.Map, window.aeromapVersion the version last applied.
 */
(function () {
  'use strict';

  /** How often layers.js is reloaded in live mode (ms). */
  const POLL_MS = 2000;
  /** Zoom levels beyond a layer's maxzoom, shown by upscaling its last level. */
  const OVERZOOM = 2;
  /** Zoom levels the map may be zoomed out below the layers' minzoom. */
  const UNDERZOOM = 2;
  /** Shown in place of a missing tile (a transparent 1 × 1 GIF). */
  const EMPTY_TILE = 'data:image/gif;base64,R0lGODlhAQABAIAAAAAAAP///yH5BAEAAAAALAAAAAABAAEAAAIBRAA7';
  /** The id of the <script> element holding layers.js. */
  const SCRIPT_ID = 'aeromap-layers';

  const state = {
    map: null,        // L.Map
    control: null,    // L.Control.Layers
    entries: {},      // layer id -> {cfg, layer}
    version: null,    // the config version applied
    live: false,      // whether layers.js is polled
    polling: false,   // whether a reload of layers.js is pending
    fitted: false     // whether the view was fitted to the layers' bounds
  };

  /** The tile URL template of a layer for a config version ("?v=" busts the browser's cache). */
  function tileUrl(cfg, version) {
    return version ? cfg.url + '?v=' + version : cfg.url;
  }

  /** Leaflet bounds from [west, south, east, north]. */
  function latLngBounds(bounds) {
    return L.latLngBounds([bounds[1], bounds[0]], [bounds[3], bounds[2]]);
  }

  /** L.TileLayer options: native zooms and bounds, so no tile outside the layer is requested. */
  function tileOptions(cfg) {
    return {
      minZoom: 0,
      maxZoom: cfg.maxzoom + OVERZOOM,
      minNativeZoom: cfg.minzoom,
      maxNativeZoom: cfg.maxzoom,
      bounds: latLngBounds(cfg.bounds),
      errorTileUrl: EMPTY_TILE,
      className: 'aeromap-layer-' + cfg.id
    };
  }

  /** Formats a position as "lat, lon" with 6 decimals. */
  function formatLatLng(latlng) {
    const p = latlng.wrap();
    return p.lat.toFixed(6) + ', ' + p.lng.toFixed(6);
  }

  /** A control showing the coordinates under the cursor. */
  const CoordsControl = L.Control.extend({
    options: { position: 'bottomleft' },
    onAdd: function (map) {
      const div = L.DomUtil.create('div', 'aeromap-coords');
      div.title = 'latitude, longitude (WGS 84)';
      div.textContent = '\u2013';
      L.DomEvent.disableClickPropagation(div);
      map.on('mousemove', function (e) { div.textContent = formatLatLng(e.latlng); });
      return div;
    }
  });

  /** Creates the map with its scale bar, coordinates and layers controls. */
  function createMap() {
    const map = L.map('map', { zoomControl: true });
    map.setView([0, 0], 2);
    L.control.scale({ metric: true, imperial: false }).addTo(map);
    new CoordsControl().addTo(map);
    state.control = L.control.layers({}, {}, { collapsed: true }).addTo(map);
    state.map = map;
    window.aeromapMap = map;
    return map;
  }

  /** Creates the tile layer of a config entry and lists it in the layers control. */
  function addLayer(cfg, version) {
    const layer = L.tileLayer(tileUrl(cfg, version), tileOptions(cfg));
    if (cfg.overlay) {
      state.control.addOverlay(layer, cfg.name);
    } else {
      state.control.addBaseLayer(layer, cfg.name);
    }
    state.entries[cfg.id] = { cfg: cfg, layer: layer };
  }

  /** Applies a new version to an existing layer: new extent and zooms, tiles fetched again. */
  function refreshLayer(entry, cfg, version) {
    L.setOptions(entry.layer, tileOptions(cfg));
    entry.cfg = cfg;
    entry.layer.setUrl(tileUrl(cfg, version));  // redraws when the layer is on the map
  }

  /** Removes a layer that is no longer in the config. */
  function removeLayer(id) {
    const entry = state.entries[id];
    state.control.removeLayer(entry.layer);
    state.map.removeLayer(entry.layer);
    delete state.entries[id];
  }

  /** Shows a base layer when none is shown: the orthophoto, else the first base layer. */
  function ensureBaseLayer(layers) {
    const bases = layers.filter(function (cfg) { return !cfg.overlay; });
    const shown = bases.some(function (cfg) { return state.map.hasLayer(state.entries[cfg.id].layer); });
    if (shown || bases.length === 0) {
      return;
    }
    const ortho = bases.filter(function (cfg) { return cfg.id === 'ortho'; })[0] || bases[0];
    state.entries[ortho.id].layer.addTo(state.map);
  }

  /** Sets the map's zoom range from the layers and fits the view once to their bounds. */
  function updateView(layers) {
    if (layers.length === 0) {
      return;
    }
    const map = state.map;
    const maxzoom = Math.max.apply(null, layers.map(function (cfg) { return cfg.maxzoom; }));
    const minzoom = Math.min.apply(null, layers.map(function (cfg) { return cfg.minzoom; }));
    map.setMinZoom(Math.max(0, minzoom - UNDERZOOM));
    map.setMaxZoom(maxzoom + OVERZOOM);
    if (!state.fitted) {
      const bounds = latLngBounds(layers[0].bounds);
      layers.forEach(function (cfg) { bounds.extend(latLngBounds(cfg.bounds)); });
      map.fitBounds(bounds, { animate: false });
      state.fitted = true;
    }
  }

  /** Loads layers.js again (a new <script>, the old one removed), then schedules the next load. */
  function reloadConfig() {
    const old = document.getElementById(SCRIPT_ID);
    const script = document.createElement('script');
    const done = function () {
      if (old && old.parentNode) {
        old.parentNode.removeChild(old);
      }
      script.id = SCRIPT_ID;
      state.polling = false;
      schedulePoll();
    };
    script.onload = done;
    script.onerror = done;  // layers.js missing for a moment: try again later
    script.src = 'layers.js?t=' + Date.now();
    document.head.appendChild(script);
  }

  /** Schedules the next reload of layers.js when live. */
  function schedulePoll() {
    if (state.live && !state.polling) {
      state.polling = true;
      window.setTimeout(reloadConfig, POLL_MS);
    }
  }

  /** Applies a configuration from layers.js: the first one builds the map, later ones update it. */
  function applyConfig(config) {
    const version = config.version || 0;
    const layers = config.layers || [];
    if (!state.map) {
      createMap();
    }
    if (version !== state.version) {  // normally higher; a new run may start again from 0
      const ids = layers.map(function (cfg) { return cfg.id; });
      Object.keys(state.entries).forEach(function (id) {
        if (ids.indexOf(id) < 0) {
          removeLayer(id);
        }
      });
      layers.forEach(function (cfg) {
        const entry = state.entries[cfg.id];
        if (entry) {
          refreshLayer(entry, cfg, version);
        } else {
          addLayer(cfg, version);
        }
      });
      updateView(layers);
      ensureBaseLayer(layers);
      state.version = version;
      window.aeromapVersion = version;
    }
    state.live = Boolean(config.live);
    schedulePoll();
  }

  window.aeromapLayers = applyConfig;

  // layers.js missing: still show an (empty) map.
  window.addEventListener('load', function () {
    if (!state.map) {
      applyConfig({ version: 0, live: false, layers: [] });
    }
  });
}());
