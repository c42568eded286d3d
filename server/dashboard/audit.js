// echo4d dashboard: the audit of the accuracy claim. The server renders the converged reference
// of a recent frame in its spare time and measures the frame's error (mad-covered: mean abs.
// difference over covered pixels, 8-bit sRGB in [0, 1]). This chart draws that measured error
// (dots, red where it exceeded the minimum accuracy) beside the error every frame claims (the
// controller's estimate: the frontier's, corrected by the audits) and the bound; the table lists
// the newest audits. Loaded after app.js: app.js calls its handlers (clear, frame, stats) through
// window.echo4dHooks; it uses window.echo4d's chart window and series helpers.
'use strict';
(function () {
  const $ = (id) => document.getElementById(id);
  const app = window.echo4d;
  if (!app) return;
  const WINDOW_S = app.windowS;
  const REDRAW_MS = 250;
  const ROWS = 12;

  const frames = { t: [], est: [], bound: [] };   // one entry per published frame
  const audits = { t: [], measured: [], over: [] }; // one entry per finished audit
  const frameTime = new Map();                    // frame number → when it was shown
  let lastAudited = -1;
  let bound = null;
  let dirty = true;
  let chart = null;

  function clear() {
    app.empty(frames, audits);
    frameTime.clear();
    lastAudited = -1;
    dirty = true;
  }

  const onFrame = (m) => {
    const now = Date.now() / 1000;
    frames.t.push(now);
    frames.est.push(m.error_mad_covered);
    frames.bound.push(bound);
    frameTime.set(m.frame, now);
    for (const [f, t] of frameTime) {
      if (t >= now - WINDOW_S) break;
      frameTime.delete(f);
    }
    app.trim(frames);
    dirty = true;
  };

  const fmt4 = (v) => (v == null || !Number.isFinite(v) ? '–' : v.toFixed(4));

  const onStats = (s) => {
    bound = s.scene ? s.scene.max_error_mad_covered : null;
    const a = s.audit;
    if (!a) return;
    const now = Date.now() / 1000;
    for (const r of a.recent || []) {
      if (r.frame <= lastAudited) continue;
      lastAudited = r.frame;
      // At the time the audited frame was shown; an older one at the left edge.
      const t = frameTime.has(r.frame) ? frameTime.get(r.frame) : now - WINDOW_S;
      let k = audits.t.length;
      while (k > 0 && audits.t[k - 1] > t) k--;
      audits.t.splice(k, 0, t);
      audits.measured.splice(k, 0, r.measured_error_mad_covered);
      audits.over.splice(k, 0, r.exceeded ? r.measured_error_mad_covered : null);
      dirty = true;
    }
    app.trim(audits);
    const last = a.last;
    $('now-audit').textContent = last
      ? fmt4(last.measured_error_mad_covered) +
        (Number.isFinite(last.ratio) ? ' (×' + last.ratio.toFixed(2) + ')' : '')
      : (a.in_progress ? 'auditing…' : '–');
    $('now-scale').textContent = s.error_scale == null ? '–' : '×' + s.error_scale.toFixed(2);
    $('audit-summary').textContent = a.audited + ' audited, ' + a.exceeded + ' over the bound' +
      (a.abandoned ? ', ' + a.abandoned + ' abandoned' : '') +
      (a.mean_ratio == null ? '' : ' · measured/estimated ' + a.mean_ratio.toFixed(2) + ' (geometric mean)') +
      (a.in_progress ? ' · auditing frame ' + a.in_progress.frame + ' (' + a.in_progress.steps_done + '/' + a.in_progress.steps + ' slices)' : '');
    renderAudits(a.recent || []);
  };
  (window.echo4dHooks || (window.echo4dHooks = [])).push({ clear, frame: onFrame, stats: onStats });

  function renderAudits(list) {
    const rows = [];
    for (let i = list.length - 1; i >= 0 && rows.length < ROWS; i--) {
      const r = list[i];
      const tr = document.createElement('tr');
      if (r.exceeded) tr.className = 'exceeded';
      const s = r.settings;
      const cells = [
        String(r.frame),
        s.method + ' d=' + s.slice_distance.toFixed(2) + ' n=' + s.subsamples,
        fmt4(r.measured_error_mad_covered),
        fmt4(r.estimated_error_mad_covered),
        Number.isFinite(r.ratio) ? r.ratio.toFixed(2) : '–',
        r.bound == null ? 'none' : String(r.bound),
        (r.cost_s * 1000).toFixed(0) + ' ms / ' + r.pieces,
      ];
      cells.forEach((text, k) => {
        const td = document.createElement('td');
        td.textContent = text;
        if (k !== 1) td.className = 'num';
        tr.appendChild(td);
      });
      rows.push(tr);
    }
    $('audits').replaceChildren(...rows);
  }

  // One table for uPlot: frames and audits merged on time (nulls where a series has no value).
  function data() {
    const t = [], est = [], bnd = [], meas = [], over = [];
    let i = 0, j = 0;
    while (i < frames.t.length || j < audits.t.length) {
      if (j >= audits.t.length || (i < frames.t.length && frames.t[i] <= audits.t[j])) {
        t.push(frames.t[i]); est.push(frames.est[i]); bnd.push(frames.bound[i]); meas.push(null); over.push(null);
        i++;
      } else {
        t.push(audits.t[j]); est.push(null); bnd.push(null); meas.push(audits.measured[j]); over.push(audits.over[j]);
        j++;
      }
    }
    return [t, est, bnd, meas, over];
  }

  function setup() {
    if (typeof uPlot === 'undefined') return;
    const el = $('chart-error');
    const axis = { stroke: '#8a96a3', grid: { stroke: '#2c333d', width: 1 }, ticks: { stroke: '#2c333d' } };
    const dots = (size) => ({ show: true, size, fill: null });
    const fmt = (u, v) => (v == null ? '–' : v.toFixed(4));
    chart = new uPlot({
      width: Math.max(200, el.clientWidth || 400),
      height: 150,
      scales: { x: { time: true }, y: { range: (u, min, max) => [0, Math.max(0.01, (max || 0) * 1.25)] } },
      series: [
        { label: 'time', value: (u, v) => (v == null ? '–' : new Date(v * 1000).toLocaleTimeString()) },
        { label: 'estimated', stroke: '#58a6ff', width: 1.5, spanGaps: true, value: fmt },
        { label: 'bound', stroke: '#f85149', width: 1.5, dash: [6, 4], spanGaps: true, value: fmt },
        { label: 'measured (audit)', stroke: '#3fb950', width: 0, paths: () => null, points: Object.assign(dots(7), { fill: '#3fb950' }), value: fmt },
        { label: 'over the bound', stroke: '#f85149', width: 0, paths: () => null, points: Object.assign(dots(11), { width: 2 }), value: fmt },
      ],
      axes: [
        Object.assign({}, axis, { values: (u, splits) => splits.map((v) => Math.round(v - Date.now() / 1000) + ' s') }),
        Object.assign({ size: 55 }, axis),
      ],
      legend: { show: true, live: false },
      cursor: { drag: { x: false, y: false } },
    }, data(), el);
    window.addEventListener('resize', () => chart.setSize({ width: Math.max(200, el.clientWidth), height: 150 }));
  }

  setInterval(() => {
    if (!dirty || !chart) return;
    dirty = false;
    const now = Date.now() / 1000;
    const d = data();
    chart.setData(d, true);
    chart.setScale('x', { min: now - WINDOW_S, max: now });
    $('chart-error').dataset.points = String(d[0].length);
    $('chart-error').dataset.audits = String(audits.t.length);
  }, REDRAW_MS);

  setup();
})();
