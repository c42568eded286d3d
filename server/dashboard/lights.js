// echo4d dashboard: the lights (key light intensity, softness and colour; an optional fill
// light, from either side), the TF's light extinction per channel (the shadow colour), and the
// pipeline the renderer chose for the last frame. Loaded after app.js: uses window.echo4d and
// registers its handlers in window.echo4dHooks;
// every change is one PUT /api/scene with `lights` (the first light keeps the direction the
// light sliders give) or `extinction`.
'use strict';
(function () {
  const $ = (id) => document.getElementById(id);
  const app = window.echo4d;
  if (!app) return;
  const DEFAULT_LIGHT = { direction: [-0.4, 0.5, 0.77], color: [1, 1, 1], intensity: 1, softness_deg: 20 };

  const hex = (c) => '#' + c.map((v) => Math.round(Math.max(0, Math.min(1, v)) * 255)
    .toString(16).padStart(2, '0')).join('');
  const rgb = (h) => [1, 3, 5].map((i) => parseInt(h.slice(i, i + 2), 16) / 255);
  const num = (id) => Number($(id).value);
  function show(id, v, digits) {
    $(id).value = String(v);
    $(id + '-out').textContent = digits == null ? String(Math.round(v)) : Number(v).toFixed(digits);
  }

  // The lights as the controls say: the key light aimed by the light-direction sliders, and
  // the fill light when it is on.
  let current = [DEFAULT_LIGHT];
  function lightsFromControls() {
    const key = Object.assign({}, current[0] || DEFAULT_LIGHT, {
      direction: app.lightDir(num('light-az'), num('light-el')),
      intensity: num('key-int'),
      softness_deg: num('key-soft'),
      color: rgb($('key-color').value),
    });
    const out = [key];
    if ($('fill-on').checked) {
      out.push(Object.assign({}, current[1] || DEFAULT_LIGHT, {
        direction: app.lightDir(num('fill-az'), num('fill-el')),
        intensity: num('fill-int'),
        softness_deg: (current[1] && current[1].softness_deg) || 35,
      }));
    }
    return out;
  }
  const sendLights = app.throttled(() => {
    const lights = lightsFromControls();
    // light_dir too: the direction sliders keep aiming the first light.
    return { lights, light_dir: lights[0].direction };
  });
  const sendExtinction = app.throttled(() => ({ extinction: [num('ext-r'), num('ext-g'), num('ext-b')] }));

  const ranges = [['key-int', 2], ['key-soft', null], ['fill-az', null], ['fill-el', null], ['fill-int', 2]];
  for (const [id, digits] of ranges) {
    $(id).addEventListener('input', () => { show(id, $(id).value, digits); sendLights(); });
    $(id).addEventListener('change', sendLights);
  }
  $('key-color').addEventListener('change', sendLights);
  $('fill-on').addEventListener('change', sendLights);
  for (const id of ['ext-r', 'ext-g', 'ext-b']) {
    $(id).addEventListener('input', sendExtinction);
    $(id).addEventListener('change', sendExtinction);
  }
  $('ext-reset').addEventListener('click', () => { app.putScene({ extinction: null }); });

  // The server's scene (not while the user edits: app.js holds those back).
  const hooks = window.echo4dHooks || (window.echo4dHooks = []);
  const onScene = (scene, effective) => {
    current = effective.lights && effective.lights.length ? effective.lights : [];
    const key = current[0];
    if (key) {
      show('key-int', key.intensity, 2);
      show('key-soft', key.softness_deg);
      $('key-color').value = hex(key.color);
    }
    const fill = current[1];
    $('fill-on').checked = Boolean(fill);
    if (fill) {
      const [az, el] = app.lightAngles(fill.direction);
      show('fill-az', az);
      show('fill-el', el);
      show('fill-int', fill.intensity, 2);
    }
    const k = effective.extinction || [1, 1, 1];
    $('ext-r').value = String(k[0]);
    $('ext-g').value = String(k[1]);
    $('ext-b').value = String(k[2]);
  };

  // What the renderer modelled for the last frame.
  const onStats = (s) => {
    const p = s.pipeline;
    if (!p) { $('now-pipeline').textContent = '–'; return; }
    const parts = [];
    parts.push(p.lights === 0 ? 'no light' : p.lights + (p.lights === 1 ? ' light' : ' lights'));
    if (p.light_buffer !== 'none') parts.push(p.light_buffer + ' buffer');
    if (p.light_cell > 1) parts.push('light cells of ' + p.light_cell + '×' + p.light_cell + ' px');
    if (p.passes > 1) parts.push(p.passes + ' passes');
    if (p.early_termination) parts.push('early termination');
    if (p.empty_space_skipping) parts.push('skipping');
    if (p.crop) parts.push('crop');
    if (p.preintegration) parts.push('pre-integration');
    $('now-pipeline').textContent = parts.join(' · ');
  };
  hooks.push({ scene: onScene, stats: onStats });
})();
