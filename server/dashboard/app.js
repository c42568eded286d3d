// echo4d live dashboard. Plain browser JavaScript, no build step; charts by uPlot (vendor/).
//
// One WebSocket (/ws) brings frames (a JSON "frame" message, then the image as a binary
// message) and statistics (a JSON "stats" message every ~0.5 s). Controls write with
// PUT /api/scene. The connection badge shows the state; a lost connection is retried with
// exponential backoff (0.5 s doubling to 10 s, with jitter), so a restarted server is picked up
// by itself.
'use strict';
(function () {
  const $ = (id) => document.getElementById(id);
  const WINDOW_S = 60;            // charts show the last minute
  const STALL_MS = 5000;          // no message for this long: the connection is dead
  const BACKOFF_MIN_MS = 500;
  const BACKOFF_MAX_MS = 10000;
  const PUT_THROTTLE_MS = 80;     // slider / drag updates at most this often
  const EDIT_HOLD_MS = 1500;      // after a user edit, server values do not overwrite controls
  const REDRAW_MS = 250;

  const params = new URLSearchParams(location.search);
  const hashToken = /(?:^#|&)token=([^&]+)/.exec(location.hash);
  if (hashToken) {
    sessionStorage.setItem('echo4d-token', decodeURIComponent(hashToken[1]));
    history.replaceState(null, '', location.pathname + location.search);
  }

  // The page's other scripts (lights.js, review.js, audit.js) register objects of named
  // handlers here: open, text, holdImage, streamChanged, click3d, clear, frame, stats, scene.
  const hooks = window.echo4dHooks || (window.echo4dHooks = []);
  // Calls every extension's `name` handler; true when one of them returned true.
  function hook(name, ...args) {
    let claimed = false;
    for (const h of hooks) if (typeof h[name] === 'function') claimed = h[name](...args) || claimed;
    return claimed;
  }

  const st = {
    ws: null,
    attempt: 0,
    reconnectTimer: null,
    stream: params.get('stream') || '',   // '' = follow the first stream
    shown: null,                          // the stream the server says we see
    options: null,
    scene: null,
    lastMsg: 0,
    pendingMeta: null,
    imgUrl: null,
    arrivals: [],
    frames: 0,
    editUntil: 0,
    dragging: null,
    prevCounts: null,
    token: sessionStorage.getItem('echo4d-token') || '',
  };

  // ---------- connection state ----------
  function setConn(state, text) {
    const el = $('conn');
    el.className = 'conn conn-' + state;
    el.dataset.state = state;
    el.textContent = text || state;
  }

  function connect() {
    st.reconnectTimer = null;
    setConn(st.attempt ? 'reconnecting' : 'connecting',
      st.attempt ? 'reconnecting (attempt ' + st.attempt + ')…' : 'connecting…');
    const proto = location.protocol === 'https:' ? 'wss://' : 'ws://';
    const q = st.stream ? '?stream=' + encodeURIComponent(st.stream) : '';
    let ws;
    try {
      ws = new WebSocket(proto + location.host + '/ws' + q);
    } catch (e) {
      scheduleReconnect();
      return;
    }
    ws.binaryType = 'blob';
    st.ws = ws;
    ws.onopen = () => {
      st.attempt = 0;
      st.lastMsg = Date.now();
      setConn('live', 'live');
      hook('open', ws);
    };
    ws.onmessage = (ev) => {
      if (st.ws !== ws) return;
      st.lastMsg = Date.now();
      if (typeof ev.data === 'string') {
        let msg;
        try { msg = JSON.parse(ev.data); } catch (e) { return; }
        onText(msg);
      } else {
        onImage(ev.data);
      }
    };
    ws.onclose = () => {
      if (st.ws !== ws) return;
      st.ws = null;
      scheduleReconnect();
    };
    ws.onerror = () => { /* a close event follows */ };
  }

  function scheduleReconnect() {
    if (st.reconnectTimer) return;
    const base = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * Math.pow(2, st.attempt));
    const delay = Math.round(base * (0.75 + 0.5 * Math.random()));
    st.attempt += 1;
    setConn('down', 'disconnected — retry in ' + (delay / 1000).toFixed(1) + ' s');
    st.reconnectTimer = setTimeout(connect, delay);
  }

  // A half-open TCP connection gives no close event for minutes: the stats messages are a
  // heartbeat, and their absence closes the socket and reconnects.
  setInterval(() => {
    const ws = st.ws;
    if (ws && ws.readyState === WebSocket.OPEN && Date.now() - st.lastMsg > STALL_MS) {
      st.ws = null;
      setConn('stalled', 'stalled');
      try { ws.close(); } catch (e) { /* ignore */ }
      scheduleReconnect();
    }
  }, 1000);

  // ---------- messages ----------
  function onText(msg) {
    if (hook('text', msg)) return;
    switch (msg.type) {
      case 'hello':
        if (msg.options) setOptions(msg.options);
        if (msg.status) $('backend').textContent = msg.status.backend || '';
        break;
      case 'frame':
        st.pendingMeta = msg;
        onFrameMeta(msg.meta);
        break;
      case 'stats':
        onStats(msg);
        break;
      case 'shutdown':
        setConn('down', 'server shutting down');
        break;
      default:
        break;
    }
  }

  function onImage(blob) {
    const m = st.pendingMeta;
    st.pendingMeta = null;
    if (!m) return;
    // A frozen view keeps its image; the frames are still counted.
    const held = hook('holdImage');
    if (!held) {
      const url = URL.createObjectURL(new Blob([blob], { type: m.mime }));
      const img = $('frame');
      const old = st.imgUrl;
      st.imgUrl = url;
      img.onload = () => { if (old) URL.revokeObjectURL(old); };
      img.onerror = () => { if (old) URL.revokeObjectURL(old); };
      img.src = url;
    }
    $('no-frame').hidden = true;
    st.frames += 1;
    $('frames-count').textContent = String(st.frames);
    const now = performance.now();
    st.arrivals.push(now);
    while (st.arrivals.length && now - st.arrivals[0] > 2000) st.arrivals.shift();
    const n = st.arrivals.length;
    const fps = n > 1 ? (n - 1) / ((st.arrivals[n - 1] - st.arrivals[0]) / 1000) : 0;
    $('fps').textContent = fps.toFixed(1);
    const s = m.meta.settings;
    if (!held) {
      $('overlay').textContent = m.meta.stream + ' #' + m.meta.frame + ' · ' + fps.toFixed(1) +
        ' fps · ' + s.method + ' d=' + s.slice_distance.toFixed(2) + ' n=' + s.subsamples;
    }
  }

  // ---------- series ----------
  const series = {
    frame: { t: [], ft: [], dl: [], pred: [], lat: [], budget: [], d: [], n: [] },
    tick: { t: [], vps: [], mbps: [], skip: [], rej: [], p95: [] },
  };
  let dirty = true;

  // A set of series is an object of equally long arrays, `t` (seconds) among them: one entry
  // per sample. This drops the samples older than the charts' window.
  function trim(s) {
    const cut = Date.now() / 1000 - WINDOW_S;
    let k = 0;
    while (k < s.t.length && s.t[k] < cut) k++;
    if (k > 0) for (const key of Object.keys(s)) s[key].splice(0, k);
  }

  // Empties every series of the sets given.
  function empty(...sets) {
    for (const s of sets) for (const k of Object.keys(s)) s[k].length = 0;
  }

  function clearSeries() {
    empty(series.frame, series.tick);
    st.prevCounts = null;
    dirty = true;
    hook('clear');
  }

  function onFrameMeta(meta) {
    const f = series.frame;
    f.t.push(Date.now() / 1000);
    f.ft.push(meta.frame_time_s * 1000);
    f.dl.push(meta.deadline_s * 1000);
    f.pred.push(meta.predicted_s * 1000);
    f.lat.push(meta.latency_s * 1000);
    f.budget.push(st.scene ? st.scene.latency_budget_s * 1000 : null);
    f.d.push(meta.settings.slice_distance);
    f.n.push(meta.settings.subsamples);
    trim(f);
    dirty = true;
    hook('frame', meta);
  }

  const ms = (v) => (v == null ? '–' : (v * 1000).toFixed(1) + ' ms');

  function onStats(msg) {
    setStreams(msg.streams || [], msg.stream);
    if (msg.stream !== st.shown) { clearSeries(); st.shown = msg.stream; }
    if (msg.client) $('client-skipped').textContent = String(msg.client.frames_skipped);
    if (msg.status) $('backend').textContent = msg.status.backend || '';
    const s = (msg.streams || []).find((x) => x.stream === msg.stream);
    if (!s) return;
    const c = s.current;
    $('now-method').textContent = c ? c.method : '–';
    $('now-d').textContent = c ? c.slice_distance.toFixed(3) : '–';
    $('now-n').textContent = c ? String(c.subsamples) : '–';
    $('now-ft').textContent = ms(s.frame_time_s.count ? s.frame_time_s.p50 : null) + ' p50';
    $('now-dl').textContent = ms(s.deadline_s);
    $('now-pred').textContent = ms(s.predicted_s);
    $('now-lat').textContent = ms(s.latency_s.count ? s.latency_s.p95 : null);
    $('now-err').textContent = s.estimated_error_mad_covered == null ? '–' : s.estimated_error_mad_covered.toFixed(4);
    $('now-rate').textContent = s.volumes_per_s.toFixed(1) + ' vol/s · ' + s.mb_per_s.toFixed(1) + ' MB/s';
    $('now-counts').textContent = s.received + ' / ' + s.rendered;
    $('now-drops').textContent = s.skipped_stale + ' / ' + s.rejected;
    $('now-misses').textContent = String(s.deadline_misses);

    const now = Date.now() / 1000;
    const tk = series.tick;
    const prev = st.prevCounts;
    if (prev && now > prev.t) {
      const dt = now - prev.t;
      tk.t.push(now);
      tk.vps.push(s.volumes_per_s);
      tk.mbps.push(s.mb_per_s);
      tk.skip.push(Math.max(0, s.skipped_stale - prev.skip) / dt);
      tk.rej.push(Math.max(0, s.rejected - prev.rej) / dt);
      tk.p95.push(s.latency_s.count ? s.latency_s.p95 * 1000 : null);
      trim(tk);
      dirty = true;
    }
    st.prevCounts = { t: now, skip: s.skipped_stale, rej: s.rejected };

    if (s.scene) applyScene(s.scene, false);
    renderDecisions(msg.decisions || []);
    hook('stats', s);
  }

  function setStreams(list, shown) {
    const sel = $('stream');
    const names = list.map((s) => s.stream);
    const have = Array.from(sel.options).slice(1).map((o) => o.value);
    if (names.join('\n') !== have.join('\n')) {
      while (sel.options.length > 1) sel.remove(1);
      for (const n of names) {
        const o = document.createElement('option');
        o.value = n;
        o.textContent = n;
        sel.appendChild(o);
      }
    }
    sel.value = st.stream && names.includes(st.stream) ? st.stream : '';
    sel.options[0].textContent = '(first stream' + (shown && !st.stream ? ': ' + shown : '') + ')';
  }

  // The decisions come with every stats message; the table is rebuilt only when they changed.
  let decisionsKey = '';
  function renderDecisions(ds) {
    const key = JSON.stringify(ds);
    if (key === decisionsKey) return;
    decisionsKey = key;
    const body = $('decisions');
    const rows = [];
    for (let i = ds.length - 1; i >= 0; i--) {
      const d = ds[i];
      const tr = document.createElement('tr');
      if (d.changed) tr.className = 'changed';
      if (d.audit_frame != null) tr.classList.add('audited');
      const cells = [
        String(d.frame),
        d.chosen.method + ' d=' + d.chosen.slice_distance.toFixed(2) + ' n=' + d.chosen.subsamples,
        ms(d.predicted_s),
        ms(d.deadline_s),
        d.error_mad_covered.toFixed(4),
        d.reason,
      ];
      cells.forEach((text, k) => {
        const td = document.createElement('td');
        td.textContent = text;
        if (k < 5) td.className = 'num';
        tr.appendChild(td);
      });
      rows.push(tr);
    }
    body.replaceChildren(...rows);
  }

  // ---------- charts ----------
  const axis = { stroke: '#8a96a3', grid: { stroke: '#2c333d', width: 1 }, ticks: { stroke: '#2c333d' } };
  // The x axis: seconds before now (the charts always show the last minute).
  const xAxis = Object.assign({}, axis, {
    values: (u, splits) => splits.map((v) => Math.round(v - Date.now() / 1000) + ' s'),
  });
  const fmt = (digits) => (u, v) => (v == null ? '–' : v.toFixed(digits));
  // A scale from 0 to `headroom` × the largest value, and at least to `floor`.
  const fromZero = (floor, headroom) => ({ range: (u, min, max) => [0, Math.max(floor, max * headroom)] });
  // The axes of a chart of two scales: `left` on the left, `right` (`rightSize` wide, without
  // grid lines of its own) on the right.
  const twoAxes = (left, right, rightSize) => [
    Object.assign({ scale: left, size: 50 }, axis),
    Object.assign({ scale: right, side: 1, size: rightSize }, axis, { grid: { show: false } }),
  ];
  const charts = [];

  function makeChart(id, seriesDefs, data, scales, axes) {
    const el = $(id);
    const opts = {
      width: Math.max(200, el.clientWidth || 400),
      height: 130,
      scales: Object.assign({ x: { time: true } }, scales || {}),
      series: [{ label: 'time', value: (u, v) => (v == null ? '–' : new Date(v * 1000).toLocaleTimeString()) }].concat(seriesDefs),
      axes: [xAxis].concat(axes || [Object.assign({ size: 50 }, axis)]),
      legend: { show: true, live: false },
      cursor: { drag: { x: false, y: false } },
    };
    const u = new uPlot(opts, data(), el);
    charts.push({ el, u, data });
  }

  function setupCharts() {
    if (typeof uPlot === 'undefined') return;
    const f = series.frame;
    const tk = series.tick;
    makeChart('chart-frametime', [
      { label: 'frame time', stroke: '#58a6ff', width: 1.5, value: fmt(1) },
      { label: 'deadline', stroke: '#f85149', width: 1.5, dash: [6, 4], value: fmt(1) },
      { label: 'predicted', stroke: '#d29922', width: 1, value: fmt(1) },
    ], () => [f.t, f.ft, f.dl, f.pred]);
    makeChart('chart-rate', [
      { label: 'volumes/s', stroke: '#3fb950', width: 1.5, scale: 'vps', value: fmt(1) },
      { label: 'MB/s', stroke: '#a371f7', width: 1.5, dash: [5, 3], scale: 'mbps', value: fmt(1) },
    ], () => [tk.t, tk.vps, tk.mbps], {
      // Different headroom on the two scales, so two steady lines do not draw on top of each
      // other (uPlot centres a flat series).
      vps: fromZero(1, 1.25),
      mbps: fromZero(1, 1.6),
    }, twoAxes('vps', 'mbps', 50));
    makeChart('chart-quality', [
      { label: 'd (voxels)', stroke: '#58a6ff', width: 1.5, scale: 'd', value: fmt(2) },
      { label: 'n', stroke: '#d29922', width: 1.5, dash: [5, 3], scale: 'n', value: fmt(0) },
    ], () => [f.t, f.d, f.n], {
      d: fromZero(1, 1.25),
      n: fromZero(2, 2),
    }, twoAxes('d', 'n', 40));
    makeChart('chart-drops', [
      { label: 'skipped stale/s', stroke: '#d29922', width: 1.5, value: fmt(1) },
      { label: 'rejected/s', stroke: '#f85149', width: 1.5, value: fmt(1) },
    ], () => [tk.t, tk.skip, tk.rej]);
    makeChart('chart-latency', [
      { label: 'latency', stroke: '#58a6ff', width: 1.5, value: fmt(1) },
      { label: 'budget', stroke: '#f85149', width: 1.5, dash: [6, 4], value: fmt(0) },
    ], () => [f.t, f.lat, f.budget]);
    window.addEventListener('resize', () => {
      for (const c of charts) c.u.setSize({ width: Math.max(200, c.el.clientWidth), height: 130 });
    });
  }

  setInterval(() => {
    if (!dirty) return;
    dirty = false;
    const now = Date.now() / 1000;
    for (const c of charts) {
      const d = c.data();
      c.u.setData(d, true);
      c.u.setScale('x', { min: now - WINDOW_S, max: now });
      c.el.dataset.points = String(d[0].length);
    }
  }, REDRAW_MS);

  // ---------- controls ----------
  function setOptions(o) {
    st.options = o;
    const p = $('preset');
    if (p.options.length === 0) {
      for (const name of o.presets) {
        const opt = document.createElement('option');
        opt.value = name;
        opt.textContent = name;
        p.appendChild(opt);
      }
    }
    const tf = $('tf');
    if (tf.options.length === 0) {
      for (const name of o.transfer_functions || []) {
        const opt = document.createElement('option');
        opt.value = name;
        opt.textContent = name;
        tf.appendChild(opt);
      }
    }
    const m = $('method');
    if (m.options.length === 1) {
      for (const name of o.methods) {
        const opt = document.createElement('option');
        opt.value = name;
        opt.textContent = name;
        m.appendChild(opt);
      }
    }
    $('budget').max = String(Math.round(o.max_latency_budget_s * 1000));
    if (o.token_required && !st.token) $('token-row').hidden = false;
  }

  const deg = (r) => (r * 180) / Math.PI;
  const rad = (d) => (d * Math.PI) / 180;
  // Light direction from azimuth (around +y, from +z towards +x) and elevation (towards +y).
  function lightDir(azDeg, elDeg) {
    const a = rad(azDeg);
    const e = rad(elDeg);
    return [Math.cos(e) * Math.sin(a), Math.sin(e), Math.cos(e) * Math.cos(a)];
  }
  function lightAngles(v) {
    const n = Math.hypot(v[0], v[1], v[2]) || 1;
    return [deg(Math.atan2(v[0] / n, v[2] / n)), deg(Math.asin(Math.max(-1, Math.min(1, v[1] / n))))];
  }

  function setRange(id, v) {
    $(id).value = String(Math.round(v));
    $(id + '-out').textContent = String(Math.round(v));
  }

  function applyScene(scene, force) {
    st.scene = scene;
    if (!force && (Date.now() < st.editUntil || st.dragging)) return;
    const active = document.activeElement;
    const set = (id, fn) => { if (force || active !== $(id)) fn($(id)); };
    set('preset', (el) => { el.value = scene.preset; });
    set('method', (el) => { el.value = scene.method.mode === 'auto' ? 'auto' : scene.method.method; });
    set('budget', (el) => { el.value = String(Math.round(scene.latency_budget_s * 1000)); });
    set('max-error', (el) => { el.value = scene.max_error_mad_covered == null ? '' : String(scene.max_error_mad_covered); });
    // Unset (null) fields take the scene preset's values.
    const e = effective(scene);
    set('tf', (el) => { el.value = e.transfer_function || ''; });
    if (e.light_dir) {
      const [laz, lel] = lightAngles(e.light_dir);
      setRange('light-az', laz);
      setRange('light-el', lel);
    }
    setRange('cam-az', e.camera_azimuth_deg);
    setRange('cam-el', e.camera_elevation_deg);
    hook('scene', scene, e);
  }

  function effective(scene) {
    const d = (st.options && st.options.preset_defaults && st.options.preset_defaults[scene.preset]) || {};
    const pick = (v, dv, fallback) => (v != null ? v : dv != null ? dv : fallback);
    return {
      transfer_function: pick(scene.transfer_function, d.transfer_function, ''),
      light_dir: pick(scene.light_dir,
        scene.lights ? (scene.lights[0] || {}).direction : d.light_dir, null),
      camera_azimuth_deg: pick(scene.camera_azimuth_deg, d.camera_azimuth_deg, 0),
      camera_elevation_deg: pick(scene.camera_elevation_deg, d.camera_elevation_deg, 0),
      lights: pick(scene.lights, d.lights, []),
      extinction: scene.extinction,
    };
  }

  function showMessage(text, isError) {
    const el = $('message');
    el.textContent = text;
    el.className = isError ? 'error' : 'ok';
  }

  async function putScene(update) {
    const stream = st.shown;
    if (!stream) { showMessage('no stream yet', true); return null; }
    const headers = { 'Content-Type': 'application/json' };
    if (st.token) headers.Authorization = 'Bearer ' + st.token;
    let r;
    try {
      r = await fetch('api/scene?stream=' + encodeURIComponent(stream), {
        method: 'PUT', headers, body: JSON.stringify(update),
      });
    } catch (e) {
      showMessage('server unreachable', true);
      return null;
    }
    let body = null;
    try { body = await r.json(); } catch (e) { body = null; }
    if (!r.ok) {
      if (r.status === 401) $('token-row').hidden = false;
      showMessage((body && body.error) || 'HTTP ' + r.status, true);
      return null;
    }
    showMessage('applied: ' + Object.keys(update).join(', '), false);
    if (body) applyScene(body, false);
    return body;
  }

  // Sends the newest value at most every PUT_THROTTLE_MS, and always the last one.
  function throttled(makeUpdate) {
    let timer = null;
    let last = 0;
    return function () {
      st.editUntil = Date.now() + EDIT_HOLD_MS;
      const fire = () => { timer = null; last = Date.now(); putScene(makeUpdate()); };
      if (timer) return;
      const wait = Math.max(0, PUT_THROTTLE_MS - (Date.now() - last));
      timer = setTimeout(fire, wait);
    };
  }

  const sendLight = throttled(() => {
    const az = Number($('light-az').value);
    const el = Number($('light-el').value);
    return { light_dir: lightDir(az, el) };
  });
  const sendCamera = throttled(() => ({
    camera_azimuth_deg: ((Number($('cam-az').value) % 360) + 360) % 360,
    camera_elevation_deg: Number($('cam-el').value),
  }));

  for (const id of ['light-az', 'light-el']) {
    $(id).addEventListener('input', () => { $(id + '-out').textContent = $(id).value; sendLight(); });
    $(id).addEventListener('change', sendLight);
  }
  for (const id of ['cam-az', 'cam-el']) {
    $(id).addEventListener('input', () => { $(id + '-out').textContent = $(id).value; sendCamera(); });
    $(id).addEventListener('change', sendCamera);
  }
  $('preset').addEventListener('change', () => { st.editUntil = Date.now() + EDIT_HOLD_MS; putScene({ preset: $('preset').value }); });
  $('tf').addEventListener('change', () => { st.editUntil = Date.now() + EDIT_HOLD_MS; putScene({ transfer_function: $('tf').value }); });
  $('method').addEventListener('change', () => {
    st.editUntil = Date.now() + EDIT_HOLD_MS;
    const v = $('method').value;
    putScene({ method: v === 'auto' ? { mode: 'auto' } : { mode: 'fixed', method: v } });
  });
  $('budget').addEventListener('change', () => {
    st.editUntil = Date.now() + EDIT_HOLD_MS;
    const v = Number($('budget').value);
    if (!Number.isFinite(v) || v <= 0) { showMessage('latency budget must be a positive number of ms', true); return; }
    putScene({ latency_budget_s: v / 1000 });
  });
  $('max-error').addEventListener('change', () => {
    st.editUntil = Date.now() + EDIT_HOLD_MS;
    const raw = $('max-error').value.trim();
    putScene({ max_error_mad_covered: raw === '' ? null : Number(raw) });
  });
  $('token').addEventListener('change', () => {
    st.token = $('token').value;
    sessionStorage.setItem('echo4d-token', st.token);
    showMessage('token saved for this tab', false);
  });
  $('stream').addEventListener('change', () => {
    st.stream = $('stream').value;
    const u = new URL(location.href);
    if (st.stream) u.searchParams.set('stream', st.stream); else u.searchParams.delete('stream');
    history.replaceState(null, '', u.pathname + u.search);
    clearSeries();
    st.scene = null;
    st.editUntil = 0;
    hook('streamChanged');
    if (st.ws && st.ws.readyState === WebSocket.OPEN) {
      st.ws.send(JSON.stringify({ select: st.stream || null }));
    }
  });

  // Orbit by dragging on the image: 0.5° per pixel.
  const wrap = $('image-wrap');
  wrap.addEventListener('pointerdown', (ev) => {
    try { wrap.setPointerCapture(ev.pointerId); } catch (e) { /* synthetic or finished pointer */ }
    wrap.classList.add('dragging');
    st.dragging = {
      x: ev.clientX, y: ev.clientY,
      az: Number($('cam-az').value), el: Number($('cam-el').value),
      moved: 0,
    };
  });
  wrap.addEventListener('pointermove', (ev) => {
    const d = st.dragging;
    if (!d) return;
    d.moved = Math.max(d.moved, Math.abs(ev.clientX - d.x) + Math.abs(ev.clientY - d.y));
    if (d.moved < (window.echo4dClickSlop || 0)) return;
    const az = (((d.az - (ev.clientX - d.x) * 0.5) % 360) + 360) % 360;
    const el = Math.max(-89, Math.min(89, d.el + (ev.clientY - d.y) * 0.5));
    setRange('cam-az', az);
    setRange('cam-el', el);
    sendCamera();
  });
  const endDrag = (ev) => {
    const d = st.dragging;
    if (!d) return;
    st.dragging = null;
    wrap.classList.remove('dragging');
    // A press that hardly moved is a click on the image (review.js moves the planes' point).
    if (ev && ev.type === 'pointerup' && d.moved < (window.echo4dClickSlop || 0)) {
      const r = wrap.getBoundingClientRect();
      hook('click3d', ev.clientX - r.left, ev.clientY - r.top);
      return;
    }
    sendCamera();
  };
  wrap.addEventListener('pointerup', endDrag);
  wrap.addEventListener('pointercancel', endDrag);

  // What the page's other scripts may use.
  window.echo4d = {
    windowS: WINDOW_S,
    trim,
    empty,
    shown: () => st.shown,
    token: () => st.token,
    message: showMessage,
    putScene,
    throttled,
    lightDir,
    lightAngles,
    setRange,
  };

  setupCharts();
  connect();
})();
