// echo4d dashboard: slice planes, freeze and cine review. Plain browser JavaScript, no build
// step; hooks into app.js through window.echo4dHooks (the live page calls them) and uses
// window.echo4d (the stream shown, the token, the message line).
//
// Live: the page asks the WebSocket for the planes ({"planes": true}) and draws each frame's
// three planes with their crosshair and orientation letters, and where they cut the 3D view.
// Frozen: the live image stops (the stream goes on being received, rendered and counted); the
// scrubber and play/pause show the server's cine ring at the acquisition's own timing, planes
// are recomputed for the frame shown, refine re-renders it at the most accurate setting, and
// the frame or the ring can be exported. A click in a plane or on the 3D view moves the point.
'use strict';
(function () {
  const $ = (id) => document.getElementById(id);
  const COLORS = ['#e5534b', '#e3b341', '#57ab5a'];   // planes 0, 1, 2 (outlines, crosshair)
  const CURSOR_THROTTLE_MS = 120;
  const REFINE_POLL_MS = 400;
  const PREFETCH = 4;               // frame images fetched at once after a freeze
  const CLICK_SLOP_PX = 4;          // a pointer that moved less than this clicked
  const PLANE_MAX_PX = 220;         // tallest plane view

  const rv = {
    frozen: false,
    frames: [],          // the ring's frames (index, t_s, has_volume, …) while frozen
    shown: -1,           // the ring index shown while frozen
    images: new Map(),   // index → object URL of its 3D image
    refinedFrame: null,  // the frame number whose refined image is shown
    playing: false,
    play: null,          // {start: performance.now(), from: t_s, speed}
    loop: 0,
    speed: 1,
    planes: null,        // the planes JSON drawn
    atlas: null,         // its decoded image
    planesSeq: 0,        // latest planes request (older answers are dropped)
    atlasSeq: 0,         // latest planes image being decoded (older ones are not drawn)
    cursorTimer: null,
    status: null,
    down: null,
  };

  const api = () => window.echo4d;
  const stream = () => (api() && api().shown()) || '';
  const q = (extra) => '?stream=' + encodeURIComponent(stream()) + (extra || '');

  async function call(method, path, body) {
    const headers = { 'Content-Type': 'application/json' };
    const token = api() && api().token();
    if (token) headers.Authorization = 'Bearer ' + token;
    let r;
    try {
      r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (e) {
      api().message('server unreachable', true);
      return null;
    }
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    if (!r.ok) {
      api().message((data && data.error) || 'HTTP ' + r.status, true);
      return null;
    }
    return data;
  }

  // ---------- planes ----------
  // A canvas's size is set only when it changes: setting it, even to the same value,
  // reallocates and clears the canvas, and with every frame that adds up.
  function sizeCanvas(c, w, h) {
    if (c.width !== w) c.width = w;
    if (c.height !== h) c.height = h;
  }

  function setPlanes(p) {
    // Planes arrive with every frame; an image still decoding when a newer one arrives is
    // not drawn.
    const seq = ++rv.atlasSeq;
    const img = new Image();
    img.onload = () => {
      if (seq !== rv.atlasSeq) return;
      rv.planes = p;
      rv.atlas = img;
      drawPlanes();
      drawOverlay();
    };
    img.src = 'data:image/png;base64,' + p.png_base64;
    const pt = p.point.map((v) => v.toFixed(1)).join(', ');
    const w = p.point_world.map((v) => v.toFixed(1)).join(', ');
    $('mpr-info').textContent = 'point [' + pt + '] voxels · (' + w + ') mm ' + p.frame_of_reference.toUpperCase() +
      ' · frame ' + p.frame + ' · ' + (p.compute_s * 1000).toFixed(1) + ' ms';
    const review = $('review');
    review.dataset.frame = String(p.frame);
    review.dataset.point = p.point.join(',');
  }

  function drawPlanes() {
    const p = rv.planes;
    if (!p || !rv.atlas) return;
    p.planes.forEach((pl, k) => {
      const c = $('plane-' + k);
      const [sx, sy, sw, sh] = pl.rect;
      // Square pixels: the canvas keeps the plane's aspect, as wide as its share of the row
      // allows (and no taller than PLANE_MAX_PX).
      const room = Math.max(60, c.parentElement.clientWidth || PLANE_MAX_PX);
      const fit = Math.min(room / sw, PLANE_MAX_PX / sh);
      sizeCanvas(c, Math.max(1, Math.round(sw * fit)), Math.max(1, Math.round(sh * fit)));
      const g = c.getContext('2d');
      g.imageSmoothingEnabled = true;
      g.fillStyle = '#000';
      g.fillRect(0, 0, c.width, c.height);
      g.drawImage(rv.atlas, sx, sy, sw, sh, 0, 0, c.width, c.height);
      const fx = c.width / sw;
      const fy = c.height / sh;
      const x = pl.point[0] * fx;
      const y = pl.point[1] * fy;
      g.lineWidth = 1;
      g.strokeStyle = COLORS[pl.vertical];
      g.beginPath(); g.moveTo(x, 0); g.lineTo(x, c.height); g.stroke();
      g.strokeStyle = COLORS[pl.horizontal];
      g.beginPath(); g.moveTo(0, y); g.lineTo(c.width, y); g.stroke();
      g.strokeStyle = COLORS[k];
      g.lineWidth = 2;
      g.strokeRect(1, 1, c.width - 2, c.height - 2);
      g.fillStyle = '#dfe5ec';
      g.font = '11px system-ui, sans-serif';
      g.textBaseline = 'middle';
      g.textAlign = 'left'; g.fillText(pl.left, 4, c.height / 2);
      g.textAlign = 'right'; g.fillText(pl.right, c.width - 4, c.height / 2);
      g.textAlign = 'center';
      g.textBaseline = 'top'; g.fillText(pl.top, c.width / 2, 4);
      g.textBaseline = 'bottom'; g.fillText(pl.bottom, c.width / 2, c.height - 3);
      const name = $('plane-' + k + '-name');
      const label = pl.name + ' · ' + pl.pixel_mm.toFixed(2) + ' mm/px';
      if (name.textContent !== label) name.textContent = label;
    });
  }

  // Where the planes cut the 3D view, over the image.
  // Drawn again only when what it shows changed: the outlines stay put while the view and the
  // point do, and a canvas drawn again is composited again.
  let overlayKey = '';
  function drawOverlay() {
    const c = $('mpr-overlay');
    const img = $('frame');
    const wrap = $('image-wrap');
    const p = rv.planes;
    const show = !!p && $('mpr-show').checked;
    const box = imageBox(img, wrap);
    const key = JSON.stringify([wrap.clientWidth, wrap.clientHeight, box, show && p.view,
      show && p.planes.map((pl) => pl.outline)]);
    if (key === overlayKey) return;
    overlayKey = key;
    sizeCanvas(c, wrap.clientWidth, wrap.clientHeight);
    const g = c.getContext('2d');
    g.clearRect(0, 0, c.width, c.height);
    if (!show) return;
    const fx = box.w / p.view[0];
    const fy = box.h / p.view[1];
    p.planes.forEach((pl, k) => {
      if (pl.outline.length < 2) return;
      g.strokeStyle = COLORS[k];
      g.lineWidth = 1.5;
      g.beginPath();
      pl.outline.forEach(([x, y], i) => {
        const X = box.x + x * fx;
        const Y = box.y + y * fy;
        if (i === 0) g.moveTo(X, Y); else g.lineTo(X, Y);
      });
      g.closePath();
      g.stroke();
    });
  }

  // The displayed image's box inside its wrap (object-fit: contain).
  function imageBox(img, wrap) {
    const W = wrap.clientWidth;
    const H = wrap.clientHeight;
    const iw = img.naturalWidth || W;
    const ih = img.naturalHeight || H;
    const s = Math.min(W / iw, H / ih);
    return { x: (W - iw * s) / 2, y: (H - ih * s) / 2, w: iw * s, h: ih * s };
  }

  async function fetchPlanes() {
    const seq = ++rv.planesSeq;
    const idx = rv.frozen ? '&index=' + rv.shown : '';
    const r = await fetch('api/review/planes' + q(idx)).catch(() => null);
    if (!r || seq !== rv.planesSeq) return;
    if (!r.ok) {
      let e = null;
      try { e = await r.json(); } catch (x) { e = null; }
      $('mpr-info').textContent = (e && e.error) || 'no planes for this frame';
      rv.planes = null;
      drawOverlay();
      return;
    }
    setPlanes(await r.json());
  }

  async function pick(body) {
    if (rv.frozen) body.index = rv.shown;
    const m = await call('POST', 'api/mpr/pick' + q(), body);
    if (m) {
      showSettings(m);
      fetchPlanes();
    }
  }

  function planeClick(k, ev) {
    const p = rv.planes;
    if (!p) return;
    const c = $('plane-' + k);
    const pl = p.planes[k];
    const r = c.getBoundingClientRect();
    const x = ((ev.clientX - r.left) / r.width) * pl.rect[2];
    const y = ((ev.clientY - r.top) / r.height) * pl.rect[3];
    pick({ on: 'plane', plane: k, x, y });
  }

  function showSettings(m) {
    $('mpr-axes').value = m.axes;
    $('mpr-window').value = String(Math.round(m.window * 100));
    $('mpr-level').value = String(Math.round(m.level * 100));
    $('mpr-window-out').textContent = m.window.toFixed(2);
    $('mpr-level-out').textContent = m.level.toFixed(2);
  }

  let mprTimer = null;
  function sendMpr(update) {
    clearTimeout(mprTimer);
    mprTimer = setTimeout(async () => {
      const m = await call('PUT', 'api/mpr' + q(), update);
      if (m) { showSettings(m); fetchPlanes(); }
    }, 80);
  }

  // ---------- freeze and cine ----------
  function setMode(frozen) {
    rv.frozen = frozen;
    const bar = $('review-bar');
    bar.dataset.mode = frozen ? 'frozen' : 'live';
    $('rv-freeze').textContent = frozen ? 'live' : 'freeze';
    $('rv-freeze').classList.toggle('active', frozen);
    for (const id of ['rv-play', 'rv-scrub', 'rv-refine']) $(id).disabled = !frozen;
    $('review-exports').hidden = !frozen;
    if (!frozen) {
      stopPlay(false);
      for (const url of rv.images.values()) URL.revokeObjectURL(url);
      rv.images.clear();
      rv.frames = [];
      rv.shown = -1;
      rv.refinedFrame = null;
      $('rv-time').textContent = 'live';
      $('rv-scrub').value = '0';
    }
  }

  async function loadRing() {
    const st = await call('GET', 'api/review' + q());
    if (!st) return;
    rv.status = st;
    rv.frames = st.frames || [];
    rv.loop = st.loop_s;
    rv.speed = st.speed;
    const scrub = $('rv-scrub');
    scrub.max = String(Math.max(0, rv.frames.length - 1));
    await show(st.index == null ? rv.frames.length - 1 : st.index, false);
    updateExports(st);
    prefetch();
  }

  async function freeze() {
    const st = await call('POST', 'api/review/freeze' + q(), {});
    if (!st) return;
    setMode(true);
    await loadRing();
    api().message('frozen: the stream goes on being received; scrub, play, refine or export', false);
  }

  async function goLive() {
    const st = await call('POST', 'api/review/live' + q(), {});
    if (!st) return;
    setMode(false);
    api().message('live', false);
  }

  async function imageUrl(i) {
    if (rv.images.has(i)) return rv.images.get(i);
    const r = await fetch('api/review/frame' + q('&index=' + i)).catch(() => null);
    if (!r || !r.ok) return null;
    const url = URL.createObjectURL(await r.blob());
    if (rv.images.has(i)) {
      URL.revokeObjectURL(url);
      return rv.images.get(i);
    }
    rv.images.set(i, url);
    return url;
  }

  async function prefetch() {
    const order = rv.frames.map((f) => f.index);
    let next = 0;
    const worker = async () => {
      while (rv.frozen && next < order.length) {
        const i = order[next++];
        await imageUrl(i);
      }
    };
    await Promise.all(Array.from({ length: PREFETCH }, worker));
  }

  // Shows ring frame i: its image, time, planes; `sync` also moves the server's cursor.
  async function show(i, sync) {
    if (!rv.frames.length) return;
    i = Math.max(0, Math.min(rv.frames.length - 1, i));
    const changed = i !== rv.shown;
    rv.shown = i;
    const f = rv.frames[i];
    $('rv-scrub').value = String(i);
    $('rv-time').textContent = 'frame ' + (i + 1) + '/' + rv.frames.length + ' · t = ' + f.t_s.toFixed(3) + ' s' +
      (f.has_volume ? '' : ' · volume dropped');
    const s = f.settings;
    $('overlay').textContent = 'frozen · ' + stream() + ' #' + f.frame + ' · t = ' + f.t_s.toFixed(3) + ' s · ' +
      (rv.refinedFrame === f.frame ? 'refined' : s.method + ' d=' + s.slice_distance.toFixed(2) + ' n=' + s.subsamples);
    $('review-bar').dataset.index = String(i);
    updateExports(rv.status);
    if (sync) syncCursor();
    if (changed) {
      const url = await imageUrl(i);
      if (url && rv.shown === i && rv.frozen) {
        const img = $('frame');
        img.onload = drawOverlay;
        img.src = url;
      }
      fetchPlanes();
    }
  }

  function syncCursor() {
    if (rv.cursorTimer) return;
    rv.cursorTimer = setTimeout(() => {
      rv.cursorTimer = null;
      call('PUT', 'api/review/cursor' + q(), { index: rv.shown, playing: rv.playing });
    }, CURSOR_THROTTLE_MS);
  }

  function startPlay() {
    if (!rv.frames.length) return;
    rv.playing = true;
    rv.play = { start: performance.now(), from: rv.frames[Math.max(0, rv.shown)].t_s, speed: rv.speed || 1 };
    $('rv-play').textContent = 'pause';
    call('PUT', 'api/review/cursor' + q(), { index: Math.max(0, rv.shown), playing: true });
    requestAnimationFrame(tick);
  }

  function stopPlay(sync) {
    if (!rv.playing) return;
    rv.playing = false;
    rv.play = null;
    $('rv-play').textContent = 'play';
    if (sync) call('PUT', 'api/review/cursor' + q(), { index: rv.shown, playing: false });
  }

  // Replay at the acquisition's own timing: the last frame whose time has come, looping.
  function tick(now) {
    if (!rv.playing || !rv.frozen) return;
    const p = rv.play;
    const loop = rv.loop > 0 ? rv.loop : 1;
    const t = (p.from + ((now - p.start) / 1000) * p.speed) % loop;
    let i = 0;
    while (i + 1 < rv.frames.length && rv.frames[i + 1].t_s <= t) i++;
    if (i !== rv.shown) show(i, false);
    requestAnimationFrame(tick);
  }

  async function refine() {
    const st = await call('POST', 'api/review/refine' + q(), {});
    if (!st) return;
    const s = st.refine.settings;
    api().message('refining at ' + s.method + ' d=' + s.slice_distance + ' n=' + s.subsamples + '…', false);
    $('rv-refine').disabled = true;
    const poll = async () => {
      const r = await call('GET', 'api/review' + q('&frames=false'));
      if (!r || !rv.frozen) { $('rv-refine').disabled = !rv.frozen; return; }
      if (r.refine.state === 'done') {
        $('rv-refine').disabled = false;
        const f = rv.frames[rv.shown];
        if (f && r.refine.frame === f.frame) await showRefined(f.frame);
        api().message('refined in ' + r.refine.render_s.toFixed(2) + ' s', false);
      } else if (r.refine.state === 'failed') {
        $('rv-refine').disabled = false;
        api().message('refine failed: ' + r.refine.reason, true);
      } else {
        setTimeout(poll, REFINE_POLL_MS);
      }
    };
    setTimeout(poll, REFINE_POLL_MS);
  }

  // The frame shown was refined: fetch its image again (now the refined one) and its planes
  // (their outlines follow the refined view).
  async function showRefined(frame) {
    const i = rv.shown;
    const old = rv.images.get(i);
    if (old) URL.revokeObjectURL(old);
    rv.images.delete(i);
    rv.refinedFrame = frame;
    rv.shown = -1;
    await show(i, false);
    $('review-bar').dataset.refined = String(frame);
  }

  function updateExports(st) {
    const i = Math.max(0, rv.shown);
    $('rv-png').href = 'api/review/export.png' + q('&index=' + i);
    $('rv-exr').href = 'api/review/export.exr' + q('&index=' + i);
    $('rv-tar').href = 'api/review/export.tar' + q();
    const seq = $('rv-seq');
    if (st && st.volumes_from != null) {
      seq.href = 'api/review/export.seq.nrrd' + q(st.volumes_from ? '&from=' + st.volumes_from : '');
      seq.removeAttribute('aria-disabled');
      seq.title = st.volumes_from ? 'frames ' + st.volumes_from + '– (older ones no longer hold their volumes)' : 'every frame of the ring';
    } else {
      seq.removeAttribute('href');
      seq.setAttribute('aria-disabled', 'true');
      seq.title = 'no frame holds its volume any more';
    }
  }

  // With a token set, exports need it (they hand out the acquired data): the links are
  // fetched with the Authorization header and saved from a blob instead of followed.
  for (const id of ['rv-png', 'rv-exr', 'rv-tar', 'rv-seq']) {
    $(id).addEventListener('click', async (ev) => {
      const a = ev.currentTarget;
      const token = api() && api().token();
      if (!token || !a.getAttribute('href')) return;
      ev.preventDefault();
      let r;
      try {
        r = await fetch(a.getAttribute('href'), { headers: { Authorization: 'Bearer ' + token } });
      } catch (e) {
        api().message('server unreachable', true);
        return;
      }
      if (!r.ok) {
        const data = await r.json().catch(() => null);
        api().message((data && data.error) || 'HTTP ' + r.status, true);
        return;
      }
      const name = /filename="?([^";]+)"?/.exec(r.headers.get('Content-Disposition') || '');
      const url = URL.createObjectURL(await r.blob());
      const save = document.createElement('a');
      save.href = url;
      save.download = name ? name[1] : (a.getAttribute('download') || 'export');
      document.body.appendChild(save);
      save.click();
      save.remove();
      setTimeout(() => URL.revokeObjectURL(url), 10000);
    });
  }

  // ---------- hooks from app.js ----------
  const hooks = window.echo4dHooks || (window.echo4dHooks = []);
  hooks.push({
    open(ws) { ws.send(JSON.stringify({ planes: true })); },
    text(msg) {
      if (msg.type === 'planes') {
        if (!rv.frozen) setPlanes(msg.planes);
        return true;
      }
      if (msg.type === 'stats' && msg.review) {
        rv.status = rv.frozen ? Object.assign({}, msg.review, { frames: rv.frames }) : msg.review;
        const frozen = msg.review.mode === 'frozen';
        if (frozen !== rv.frozen) {
          // Frozen or resumed elsewhere (another page, the API).
          setMode(frozen);
          if (frozen) loadRing();
        }
        if (!rv.frozen) showSettings(msg.review.mpr);
        // Refined elsewhere (another page, the API): show it.
        const r = msg.review.refine;
        const f = rv.frozen && rv.frames[rv.shown];
        if (f && r.state === 'done' && r.frame === f.frame && rv.refinedFrame !== f.frame) {
          showRefined(f.frame);
        }
      }
      return false;
    },
    // While frozen the live image stays put.
    holdImage() { return rv.frozen; },
    click3d(x, y, w, h) {
      const img = $('frame');
      const box = imageBox(img, $('image-wrap'));
      const ix = ((x - box.x) / box.w) * img.naturalWidth;
      const iy = ((y - box.y) / box.h) * img.naturalHeight;
      if (ix < 0 || iy < 0 || ix > img.naturalWidth || iy > img.naturalHeight) return;
      pick({ on: 'view', x: ix, y: iy });
    },
    streamChanged() {
      setMode(false);
      rv.planes = null;
      drawOverlay();
    },
  });

  // ---------- controls ----------
  $('rv-freeze').addEventListener('click', () => (rv.frozen ? goLive() : freeze()));
  $('rv-play').addEventListener('click', () => (rv.playing ? stopPlay(true) : startPlay()));
  $('rv-refine').addEventListener('click', refine);
  $('rv-scrub').addEventListener('input', () => {
    stopPlay(false);
    show(Number($('rv-scrub').value), true);
  });
  for (let k = 0; k < 3; k++) {
    $('plane-' + k).addEventListener('click', (ev) => planeClick(k, ev));
  }
  $('mpr-axes').addEventListener('change', () => sendMpr({ axes: $('mpr-axes').value }));
  $('mpr-window').addEventListener('input', () => {
    $('mpr-window-out').textContent = (Number($('mpr-window').value) / 100).toFixed(2);
    sendMpr({ window: Number($('mpr-window').value) / 100 });
  });
  $('mpr-level').addEventListener('input', () => {
    $('mpr-level-out').textContent = (Number($('mpr-level').value) / 100).toFixed(2);
    sendMpr({ level: Number($('mpr-level').value) / 100 });
  });
  $('mpr-centre').addEventListener('click', () => sendMpr({ centre: true }));
  $('mpr-show').addEventListener('change', drawOverlay);
  window.addEventListener('resize', () => { drawPlanes(); drawOverlay(); });
  document.addEventListener('keydown', (ev) => {
    if (ev.target && /INPUT|SELECT|TEXTAREA/.test(ev.target.tagName)) return;
    if (ev.key === 'f') { rv.frozen ? goLive() : freeze(); }
    if (rv.frozen && ev.key === 'ArrowLeft') { stopPlay(false); show(rv.shown - 1, true); }
    if (rv.frozen && ev.key === 'ArrowRight') { stopPlay(false); show(rv.shown + 1, true); }
    if (rv.frozen && ev.key === ' ') { ev.preventDefault(); rv.playing ? stopPlay(true) : startPlay(); }
  });
  // The pointer moved less than CLICK_SLOP_PX between down and up: a click, not a drag.
  window.echo4dClickSlop = CLICK_SLOP_PX;
})();
