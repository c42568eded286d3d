// Ray-casting baselines (ILLUMINATION.md, "Baselines"): front-to-back marching at step d over
// the occupied slab range, TF colour only, or with central-difference gradients and
// Blinn–Phong summed over the scene's lights. Mirrors reference::raycast.

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let px = gid.x;
    let py = gid.y;
    if (px >= fr.view.x || py >= fr.view.y) {
        return;
    }
    let idx = fr.view.w + py * fr.view.x + px;
    var a = acc[idx];
    let ka = fr.shade.x;
    let d = fr.lattice.x;
    for (var k = st.range.y; k <= st.range.z; k++) {
        if (a.w < fr.shade.z) {
            break;
        }
        // Plane k of the front-to-back lattice (the same lattice as ICS).
        let z = st.z.x - f32(k) * d;
        let p = index_pos(ray_pp(px, py, z), z);
        let sv = sample_scalar(p);
        if (sv < 0.0) {
            continue;
        }
        let e = tf_sample(sv);
        let alpha = opacity(e.w * d);
        if (alpha <= 0.0) {
            continue;
        }
        var col = e.rgb * alpha;
        if (PHONG) {
            if (N_LIGHTS > 0u) {
                let gi = vec3<f32>(
                    0.5 * (trilinear(p + vec3<f32>(1.0, 0.0, 0.0)) - trilinear(p - vec3<f32>(1.0, 0.0, 0.0))),
                    0.5 * (trilinear(p + vec3<f32>(0.0, 1.0, 0.0)) - trilinear(p - vec3<f32>(0.0, 1.0, 0.0))),
                    0.5 * (trilinear(p + vec3<f32>(0.0, 0.0, 1.0)) - trilinear(p - vec3<f32>(0.0, 0.0, 1.0))),
                ) * fr.idx_per_world.xyz;
                let gv = vec3<f32>(dot(gi, fr.basis_u.xyz), dot(gi, fr.basis_w.xyz), dot(gi, fr.basis_v.xyz));
                let gl = length(gv);
                var diffuse = vec3<f32>(0.0);
                var specular = vec3<f32>(0.0);
                for (var l = 0u; l < N_LIGHTS; l++) {
                    var diff = 1.0;
                    var spec = 0.0;
                    if (gl >= 1e-6) {
                        let nrm = -gv / gl;
                        let ld = fr.lights[l].dir.xyz;
                        let h = ld + vec3<f32>(0.0, 0.0, 1.0);
                        let hl = max(length(h), 1e-12);
                        let ndh = abs(dot(nrm, h) / hl);
                        diff = abs(dot(nrm, ld));
                        // ndh ≥ 0: exp2(shin·log2(0)) = 0 is the intended limit, never NaN here.
                        spec = fr.phong.y * select(exp2(fr.phong.z * log2(ndh)), 0.0, ndh <= 0.0);
                    }
                    diffuse += diff * fr.lights[l].radiance.rgb;
                    specular += spec * fr.lights[l].radiance.rgb;
                }
                let shade = vec3<f32>(ka) + (1.0 - ka) * fr.phong.x * diffuse;
                col = col * shade + alpha * specular;
            } else {
                col = col * ka;
            }
        }
        a = vec4<f32>(a.rgb + a.w * col, a.w * (1.0 - alpha));
    }
    acc[idx] = a;
}
