// One step of the slab loop: for every light-grid cell, L_q = gather(L'_prev) and
// L'_q = L_q · t_q (light_propagate.wgsl); for every pixel, the eye samples of a slab whose
// light is complete (eye_composite.wgsl), lagging one step behind (two in paper SCS), so one
// dispatch per slice needs no barrier. Mirrors the loop of cpu::render.

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let flags = st.off.w;
    if (HAS_LIGHT && (flags & FLAG_LIGHT) != 0 && gid.x < fr.view.z && gid.y < fr.view.w) {
        let m = vec2<i32>(i32(gid.x), i32(gid.y));
        let cell = gid.y * fr.view.z + gid.x;
        var l = 1.0;
        if ((flags & FLAG_PROPAGATE) != 0) {
            l = light_propagate(m);
        }
        if ((flags & FLAG_BLUR_ONLY) != 0) {
            light[st.buf.z + cell] = l;
        } else {
            light[st.buf.y + cell] = l;
            var t = 1.0;
            if ((flags & FLAG_ATTENUATE) != 0) {
                t = light_attenuate(m);
            }
            light[st.buf.z + cell] = l * t;
        }
    }
    if ((flags & FLAG_EYE) != 0 && gid.x < fr.view.x && gid.y < fr.view.y) {
        eye_composite(gid.x, gid.y);
    }
}
