//! Interop with third-party writers and readers: fixtures written by pynrrd and SimpleITK
//! (`fixtures/files/make_fixtures.py` made them) read voxel for voxel, and files written here
//! read back by pynrrd and SimpleITK. The read-back tests need `python3` with pynrrd and
//! SimpleITK (`pip install pynrrd SimpleITK`): they skip with a reason where those are
//! missing, and fail under `CI=true`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{Scratch, frames, volume};
use protocol::file::{
    self, Encoding, Intensity, ReadOptions, SampleType, WindowSource, WriteOptions, nrrd,
};
use protocol::{CoordinateFrame, ScalarType, Voxels};
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/files")
        .join(name)
}

fn ct(x: i32, y: i32, z: i32) -> i32 {
    -1024 + 97 * x - 53 * y + 311 * z
}

/// The oblique frame of the fixtures: 30° about z, then 20° about x.
fn rotation() -> [[f64; 3]; 3] {
    let (a, b) = (30f64.to_radians(), 20f64.to_radians());
    let rz = [
        [a.cos(), -a.sin(), 0.0],
        [a.sin(), a.cos(), 0.0],
        [0.0, 0.0, 1.0],
    ];
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, b.cos(), -b.sin()],
        [0.0, b.sin(), b.cos()],
    ];
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| rx[i][k] * rz[k][j]).sum()))
}

fn close(a: f32, b: f64, what: &str) {
    assert!((f64::from(a) - b).abs() < 1e-5, "{what}: {a} vs {b}");
}

/// The CT fixtures: int16, stored range −1024 − 4·53 … −1024 + 5·97 + 3·311.
fn check_ct(f: &file::VolumeFile) {
    assert_eq!(f.mapping.stored, SampleType::I16);
    let (lo, hi) = (ct(0, 4, 0), ct(5, 0, 3));
    let Intensity::Window { window, source } = f.mapping.intensity else {
        panic!("{:?}", f.mapping)
    };
    assert_eq!(source, WindowSource::StoredRange);
    assert_eq!((window.lo, window.hi), (f64::from(lo), f64::from(hi)));
    let v = &f.frames[0];
    assert_eq!(v.dims, [6, 5, 4]);
    assert_eq!(v.frame, CoordinateFrame::Lps);
    let Voxels::U16(vox) = &v.voxels else {
        panic!()
    };
    for z in 0..4 {
        for y in 0..5 {
            for x in 0..6 {
                let want = (f64::from(ct(x, y, z) - lo) / f64::from(hi - lo) * 65535.0).round();
                assert_eq!(f64::from(vox[v.index(x as u32, y as u32, z as u32)]), want);
            }
        }
    }
    let r = rotation();
    for (a, s) in [0.8, 0.9, 1.5].into_iter().enumerate() {
        close(v.spacing[a], s, "spacing");
        for (t, want) in v.transform.iter().zip(&r) {
            close(t[a], want[a], "direction");
        }
    }
    for (row, o) in [-10.0, 20.5, 33.0].into_iter().enumerate() {
        close(v.transform[row][3], o, "origin");
    }
}

#[test]
fn reads_what_pynrrd_and_simpleitk_wrote() {
    // pynrrd: gzip int16 oblique LPS, as Slicer saves a CT.
    check_ct(
        &file::read(
            fixture("pynrrd_ct_int16_gzip_oblique.nrrd"),
            &ReadOptions::default(),
        )
        .unwrap(),
    );
    // SimpleITK: the same volume as .mha.
    check_ct(
        &file::read(
            fixture("sitk_ct_int16_oblique.mha"),
            &ReadOptions::default(),
        )
        .unwrap(),
    );

    // pynrrd: 4D .seq.nrrd, big-endian uint16, Slicer's sequence fields.
    let s = file::read(
        fixture("pynrrd_seq_uint16_be.seq.nrrd"),
        &ReadOptions::default(),
    )
    .unwrap();
    assert!(s.is_sequence);
    assert_eq!(s.frames.len(), 5);
    assert_eq!(s.times_s, Some(vec![0.0, 0.033, 0.066, 0.1, 0.133]));
    assert_eq!(s.frames[2].timestamp_us, 66_000);
    for (k, f) in s.frames.iter().enumerate() {
        let Voxels::U16(v) = &f.voxels else { panic!() };
        assert_eq!(f.dims, [4, 3, 2]);
        assert_eq!(v[f.index(3, 2, 1)], (1000 * k + 321) as u16);
        assert_eq!(f.spacing, [0.5, 0.5, 2.0]);
        assert_eq!(f.frame, CoordinateFrame::Ras);
    }

    // SimpleITK: .mhd + compressed .zraw, float outside [0, 1]: the stored range.
    let m = file::read(
        fixture("sitk_float_compressed.mhd"),
        &ReadOptions::default(),
    )
    .unwrap();
    let v = &m.frames[0];
    let value = |x: f64, y: f64, z: f64| 0.1 * x - 0.25 * y + 2.5 * z - 1.0;
    let (lo, hi) = (value(0.0, 3.0, 0.0), value(4.0, 0.0, 2.0));
    let Voxels::F32(vox) = &v.voxels else {
        panic!()
    };
    let got = vox[v.index(2, 1, 1)];
    close(got, (value(2.0, 1.0, 1.0) - lo) / (hi - lo), "float voxel");
    assert_eq!(v.spacing, [1.0, 2.0, 3.0]);
    assert_eq!(
        (v.transform[0][3], v.transform[1][3], v.transform[2][3]),
        (5.0, -6.0, 7.0)
    );

    // SimpleITK: 4D .mha, frames 0.05 s apart from 0.2 s.
    let m = file::read(fixture("sitk_4d_uint8.mha"), &ReadOptions::default()).unwrap();
    assert_eq!(m.frames.len(), 3);
    let t = m.times_s.unwrap();
    assert!(
        (t[0] - 0.2).abs() < 1e-9 && (t[2] - 0.3).abs() < 1e-9,
        "{t:?}"
    );
    for (k, f) in m.frames.iter().enumerate() {
        assert_eq!(f.dims, [4, 3, 2]);
        let Voxels::U8(v) = &f.voxels else { panic!() };
        assert_eq!(v[f.index(3, 2, 1)], (50 * k + 10 + 6 + 3) as u8);
    }
}

/// `python3` with `modules`, or None (skip) with the reason printed; under CI=true a missing
/// module fails the test.
fn python_with(modules: &str) -> Option<&'static str> {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some("python3");
    }
    let why = format!("python3 with {modules} is not available (pip install pynrrd SimpleITK)");
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true: {why}");
    }
    eprintln!("skipped: {why}");
    None
}

fn run_python(py: &str, script: &str, path: &Path) -> Value {
    let out = Command::new(py)
        .args(["-c", script])
        .arg(path)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "python failed on {}:\n{}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON from python")
}

const PYNRRD: &str = r#"
import json, sys
import numpy as np, nrrd
d, h = nrrd.read(sys.argv[1], index_order='F')
dirs = h.get('space directions')
out = {
    'dtype': d.dtype.name,
    'shape': list(d.shape),
    'space': h.get('space'),
    'kinds': h.get('kinds'),
    'dirs': [None if np.isnan(r).any() else list(map(float, r)) for r in dirs] if dirs is not None else None,
    'origin': list(map(float, h['space origin'])),
    'values': [float(x) for x in d.flatten(order='F')],
    'index_values': h.get('axis 3 index values'),
    'class': h.get('DataNodeClassName'),
}
print(json.dumps(out))
"#;

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn voxel_values(v: &Voxels) -> Vec<f64> {
    match v {
        Voxels::U8(d) => d.iter().map(|&x| f64::from(x)).collect(),
        Voxels::U16(d) => d.iter().map(|&x| f64::from(x)).collect(),
        Voxels::F32(d) => d.iter().map(|&x| f64::from(x)).collect(),
    }
}

#[test]
fn pynrrd_reads_what_we_write() {
    let Some(py) = python_with("nrrd") else {
        return;
    };
    let dir = Scratch::new("interop-pynrrd");
    // 3D, gzip, u16, rotated LPS.
    let v = volume([6, 5, 4], ScalarType::U16, 4);
    let p = dir.path("v.nrrd");
    file::write_volume(
        &p,
        &v,
        &WriteOptions {
            encoding: Encoding::Gzip,
        },
    )
    .unwrap();
    let j = run_python(py, PYNRRD, &p);
    assert_eq!(j["dtype"], "uint16");
    assert_eq!(j["shape"], serde_json::json!([6, 5, 4]));
    assert_eq!(j["space"], "left-posterior-superior");
    assert_eq!(floats(&j["values"]), voxel_values(&v.voxels));
    assert_eq!(floats(&j["origin"]), vec![10.5, -3.25, 7.0]);
    assert_eq!(floats(&j["dirs"][1]), vec![-0.75, 0.0, 0.0]);
    // 4D .seq.nrrd raw f32, and the same detached (.nhdr).
    let frames = frames([4, 3, 2], ScalarType::F32, 3);
    for name in ["s.seq.nrrd", "s.nhdr"] {
        let p = dir.path(name);
        file::write_sequence(&p, &frames, &WriteOptions::default()).unwrap();
        let j = run_python(py, PYNRRD, &p);
        assert_eq!(j["dtype"], "float32");
        assert_eq!(j["shape"], serde_json::json!([4, 3, 2, 3]));
        assert_eq!(
            j["kinds"],
            serde_json::json!(["domain", "domain", "domain", "list"])
        );
        assert_eq!(j["class"], "vtkMRMLScalarVolumeNode");
        assert_eq!(j["dirs"][3], Value::Null);
        let want: Vec<f64> = frames
            .iter()
            .flat_map(|f| voxel_values(&f.voxels))
            .collect();
        let got = floats(&j["values"]);
        assert!(
            got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-7) && got.len() == want.len()
        );
        assert!(
            j["index_values"]
                .as_str()
                .unwrap()
                .starts_with("1700000000.000000 1700000000.040000")
        );
    }
    // The recorder's growing sequence (detached header named .seq.nrrd).
    let p = dir.path("rec_000000.seq.nrrd");
    let mut a = nrrd::SequenceAppender::create(&p, &frames[0], false).unwrap();
    a.append(&frames[1]).unwrap();
    let j = run_python(py, PYNRRD, &p);
    assert_eq!(j["shape"], serde_json::json!([4, 3, 2, 2]));
    let want: Vec<f64> = frames[..2]
        .iter()
        .flat_map(|f| voxel_values(&f.voxels))
        .collect();
    assert_eq!(floats(&j["values"]).len(), want.len());
}

const SITK: &str = r#"
import json, sys
import SimpleITK as sitk
img = sitk.ReadImage(sys.argv[1])
a = sitk.GetArrayViewFromImage(img)
out = {
    'dim': img.GetDimension(),
    'size': list(img.GetSize()),
    'pixel': img.GetPixelIDTypeAsString(),
    'spacing': list(img.GetSpacing()),
    'values': [float(x) for x in a.flatten()],
    'p123': list(img.TransformIndexToPhysicalPoint((1, 2, 3) + (0,) * (img.GetDimension() - 3))),
}
print(json.dumps(out))
"#;

#[test]
fn simpleitk_reads_what_we_write() {
    let Some(py) = python_with("SimpleITK") else {
        return;
    };
    let dir = Scratch::new("interop-sitk");
    for (name, enc) in [
        ("v.mha", Encoding::Raw),
        ("v.mhd", Encoding::Gzip),
        ("w.mha", Encoding::Gzip),
    ] {
        let mut v = volume([6, 5, 4], ScalarType::U16, 8);
        // A RAS volume: MetaImage is LPS, the writer converts.
        v.frame = CoordinateFrame::Ras;
        let p = dir.path(name);
        file::write_volume(&p, &v, &WriteOptions { encoding: enc }).unwrap();
        let j = run_python(py, SITK, &p);
        assert_eq!(j["size"], serde_json::json!([6, 5, 4]), "{name}");
        assert_eq!(j["pixel"], "16-bit unsigned integer");
        assert_eq!(floats(&j["values"]), voxel_values(&v.voxels));
        let t = &v.transform;
        let ras: [f64; 3] = std::array::from_fn(|r| {
            f64::from(
                (0..3)
                    .map(|a| t[r][a] * [1.0, 2.0, 3.0][a] * v.spacing[a])
                    .sum::<f32>()
                    + t[r][3],
            )
        });
        let p123 = floats(&j["p123"]);
        for (got, want) in p123.iter().zip([-ras[0], -ras[1], ras[2]]) {
            assert!((got - want).abs() < 1e-4, "{p123:?} vs RAS {ras:?}");
        }
    }
    // 4D.
    let frames = frames([4, 3, 2], ScalarType::U8, 3);
    let p = dir.path("s.mha");
    file::write_sequence(&p, &frames, &WriteOptions::default()).unwrap();
    let j = run_python(py, SITK, &p);
    assert_eq!(j["dim"], 4);
    assert_eq!(j["size"], serde_json::json!([4, 3, 2, 3]));
    let want: Vec<f64> = frames
        .iter()
        .flat_map(|f| voxel_values(&f.voxels))
        .collect();
    assert_eq!(floats(&j["values"]), want);
    assert!((floats(&j["spacing"])[3] - 0.04).abs() < 1e-6);
}
