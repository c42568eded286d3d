// One step of the slab loop for one light of the pass: for every cell of that light's grid,
// L_q = gather(L'_prev) and L'_q = L_q · t_q (light_propagate.wgsl); for every pixel, the eye
// samples of a slab whose light is complete for every light (eye_composite.wgsl), lagging one
// step behind (two in paper SCS), so no dispatch reads what it writes and no barrier is needed
// within a dispatch. Mirrors the loop of reference::render_pass.

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let flags = st.off.w;
    if (N_LIGHTS > 0u && (flags & FLAG_LIGHT) != 0) {
        let g = fr.lights[st.buf.w].grid;
        if (gid.x < u32(g.z) && gid.y < u32(g.w)) {
            let m = vec2<i32>(i32(gid.x), i32(gid.y));
            let cell = gid.y * u32(g.z) + gid.x;
            var l = vec3<f32>(1.0);
            if ((flags & FLAG_PROPAGATE) != 0) {
                l = light_propagate(m);
            }
            if ((flags & FLAG_BLUR_ONLY) != 0) {
                light_store(st.buf.z, cell, l);
            } else {
                light_store(st.buf.y, cell, l);
                var t = vec3<f32>(1.0);
                if ((flags & FLAG_ATTENUATE) != 0) {
                    t = light_attenuate(m);
                }
                light_store(st.buf.z, cell, l * t);
            }
        }
    }
    if ((flags & FLAG_EYE) != 0 && gid.x < fr.view.x && gid.y < fr.view.y) {
        eye_composite(gid.x, gid.y);
    }
}
