//! A warm frame of the CPU path allocates nothing per slice: the allocation count of a frame
//! does not grow with the number of slices (d = 1 against d = 0.25, four times the slices), for
//! every method (and with three lights from both sides and RGB buffers), and stays small (the
//! plan and its occupancy, the output image). One test in this binary, so no other test
//! allocates while it counts. Work stealing decides how often a parallel loop splits (a
//! scratch row per split), so each count is the least of three warm frames, and growth is
//! judged against the slices added: one allocation per slice would add one per added slice.
#![allow(unsafe_code)] // the counting global allocator below

mod common;
use common::*;
use renderer::{Fidelity, Method};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

struct Counting;

// SAFETY: forwards every call to the system allocator unchanged; it only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which `System` shares.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` through `alloc` above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as for `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static COUNTING: Counting = Counting;

#[test]
fn warm_frames_allocate_nothing_per_slice() {
    let vol = sphere_plane(40);
    let mut r = cpu();
    // Several lights from both sides (two passes) with chromatic extinction (RGB buffers).
    let lit = |s: &mut renderer::Scene| {
        let l = s.lights[0];
        s.lights.push(renderer::Light {
            direction: [0.6, -0.2, 0.77],
            ..l
        });
        s.lights.push(renderer::Light {
            direction: [0.3, 0.4, -0.85],
            ..l
        });
        for p in &mut s.transfer_function.points {
            p.extinction = Some([0.35, 0.7, 1.0]);
        }
    };
    let one = |_: &mut renderer::Scene| {};
    type Tweak<'a> = &'a dyn Fn(&mut renderer::Scene);
    let cases: [(Method, Fidelity, Tweak<'_>); 10] = [
        (Method::Ics, Fidelity::Default, &one),
        (Method::Scs, Fidelity::Default, &one),
        (Method::Scs, Fidelity::Paper, &one),
        (Method::PiIcs, Fidelity::Default, &one),
        (Method::PiScs, Fidelity::Default, &one),
        (Method::Raycast, Fidelity::Default, &one),
        (Method::RaycastPhong, Fidelity::Default, &one),
        (Method::Ics, Fidelity::Default, &lit),
        (Method::Scs, Fidelity::Paper, &lit),
        (Method::PiScs, Fidelity::Default, &lit),
    ];
    for (method, fidelity, edit) in cases {
        let count = |d: f32, r: &mut renderer::Renderer| {
            let mut s = scene(method, "sharp", 64);
            s.slice_distance = d;
            s.fidelity = fidelity;
            edit(&mut s);
            r.render(&vol, &s).unwrap(); // warm: tables for this d, buffers
            let mut least = u64::MAX;
            let mut slices = 0;
            for _ in 0..3 {
                let before = ALLOCATIONS.load(Ordering::Relaxed);
                let f = r.render(&vol, &s).unwrap();
                least = least.min(ALLOCATIONS.load(Ordering::Relaxed) - before);
                slices = f.stats.slices;
            }
            (least, slices, s.lights.len().max(1))
        };
        let (coarse, few, lights) = count(1.0, &mut r);
        let (fine, many, _) = count(0.25, &mut r);
        eprintln!(
            "{method} {fidelity:?}: {coarse} allocations at {few} slices, {fine} at {many} slices"
        );
        assert!(many >= 3 * few, "{method}: {many} vs {few} slices");
        // Work stealing splits the per-frame brick scan and each light's set-up differently
        // from frame to frame: a few allocations of slack; one per slice would be ~150 more.
        let added = u64::from(many - few);
        assert!(
            fine <= coarse + added / 4,
            "{method} {fidelity:?}: {fine} allocations at {many} slices vs {coarse} at {few}"
        );
        // Per frame: the frame's own buffers, the brick scan's splits, and each light's
        // schedule and buffer views (three lights on two sides: about 210).
        let per_frame = 64 + 64 * lights as u64;
        assert!(
            coarse <= per_frame,
            "{method} {fidelity:?}: {coarse} allocations per frame (at most {per_frame} with {lights} light(s))"
        );
    }
}
