//! End-to-end run of the trade study's tiny configuration (one scene, three ICS settings plus the
//! references, two viewpoints, 32² viewport, CPU path): the CSVs, the report, the plots and the
//! frontier file are produced and consistent with each other.

use std::path::Path;
use std::process::Command;

/// Parses a CSV written by `tradeoff` (no quoting: every field is a name or a number).
fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect::<Vec<_>>())
        .collect();
    (header, rows)
}

fn col(header: &[String], name: &str) -> usize {
    header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name}"))
}

#[test]
fn tiny_study_end_to_end() {
    let dir = std::env::temp_dir().join(format!("tradeoff-smoke-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let status = Command::new(env!("CARGO_BIN_EXE_tradeoff"))
        .args(["--tiny", "--quiet", "--out"])
        .arg(&dir)
        .status()
        .unwrap();
    assert!(status.success(), "tradeoff --tiny failed: {status}");

    let (h, rows) = read_csv(&dir.join("tradeoff/measurements.csv"));
    for r in &rows {
        assert_eq!(r.len(), h.len(), "ragged row {r:?}");
    }
    let (scene, method, d, n, fid) = (
        col(&h, "scene"),
        col(&h, "method"),
        col(&h, "d"),
        col(&h, "n"),
        col(&h, "fidelity"),
    );
    let (conv, paper, views, t) = (
        col(&h, "conv_mad_covered"),
        col(&h, "paper_mad"),
        col(&h, "views"),
        col(&h, "time_median_s"),
    );
    let num = |r: &Vec<String>, c: usize| r[c].parse::<f64>().unwrap();
    let find = |m: &str, dd: f64, f: &str| {
        rows.iter()
            .find(|r| r[method] == m && (num(r, d) - dd).abs() < 1e-9 && r[fid] == f)
            .unwrap_or_else(|| panic!("no row {m} d={dd} {f}"))
    };
    // Three settings + the converged reference + the paper's reference.
    assert_eq!(rows.len(), 5, "{rows:?}");
    assert!(
        rows.iter()
            .all(|r| r[scene] == "sphere-plane" && r[n] == "0")
    );
    assert!(rows.iter().all(|r| num(r, views) == 2.0 && num(r, t) > 0.0));
    assert!(rows.iter().all(|r| r[col(&h, "non_finite")] == "0"));
    // Each reference against itself is 0 (computed, not assumed).
    let reference = find("ics", 0.25, "default");
    assert_eq!(num(reference, conv), 0.0);
    assert_eq!(reference[col(&h, "conv_psnr_db")], "inf");
    let paper_ref = find("ics", 0.25, "paper");
    assert_eq!(num(paper_ref, paper), 0.0);
    assert!(
        num(paper_ref, conv) > 0.0,
        "paper mode differs from the converged image"
    );
    // ICS error against the converged reference shrinks as d shrinks.
    let e: Vec<f64> = [2.0, 1.0, 0.5]
        .iter()
        .map(|&dd| num(find("ics", dd, "default"), conv))
        .collect();
    assert!(e[0] > e[1] && e[1] > e[2] && e[2] > 0.0, "{e:?}");

    // Every frame is in frames.csv and agrees with the aggregate.
    let (fh, frows) = read_csv(&dir.join("tradeoff/frames.csv"));
    assert_eq!(frows.len(), 10);
    let fconv = col(&fh, "conv_mad_covered");
    let fd = col(&fh, "d");
    let mean_d1: f64 = frows
        .iter()
        .filter(|r| r[fd] == "1" && r[col(&fh, "fidelity")] == "default")
        .map(|r| r[fconv].parse::<f64>().unwrap())
        .sum::<f64>()
        / 2.0;
    assert!((mean_d1 - e[1]).abs() < 2e-6, "{mean_d1} vs {}", e[1]);

    // Frontier: the server's schema, the product's error (covered pixels, as `conv` above),
    // Pareto-ordered, no reference point.
    let fr: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("frontier.json")).unwrap()).unwrap();
    let arr = fr.as_array().unwrap();
    assert_eq!(arr.len(), 1);
    assert_eq!(arr[0]["schema_version"], 3);
    assert_eq!(arr[0]["scene_class"], "sphere-plane");
    assert_eq!(arr[0]["error_metric"], renderer::metrics::ERROR_METRIC);
    assert_eq!(arr[0]["reference_slice_distance"], 0.25);
    let pts = arr[0]["points"].as_array().unwrap();
    assert!(!pts.is_empty());
    let mut last_cost = f64::INFINITY;
    let mut last_err = -1.0;
    for p in pts {
        assert_eq!(p.as_object().unwrap().len(), 5, "{p}");
        assert_eq!(p["method"], "ics");
        assert_eq!(p["subsamples"], 0);
        let (c, er) = (
            p["relative_cost"].as_f64().unwrap(),
            p["error_mad_covered"].as_f64().unwrap(),
        );
        assert!(p["slice_distance"].as_f64().unwrap() > 0.25);
        // Most accurate first: cost falls, error rises.
        assert!(c <= last_cost && er > last_err, "{pts:?}");
        (last_cost, last_err) = (c, er);
    }
    // The front is the Pareto set of the measured settings (costs from this run's frame times,
    // so which settings it holds depends on the machine; the rule does not): each point is a
    // measurement, and a measured setting is on it exactly when no other dominates it. The CSV
    // holds times to the microsecond and the frontier costs to four decimals, so a cost from
    // the CSV is good to `slack` (a frame of a few hundred microseconds makes that about
    // 0.3 %), and a setting whose cost is that close to another's is not judged.
    let t1 = num(find("ics", 1.0, "default"), t);
    let measured: Vec<(f64, f64, f64, f64)> = [2.0, 1.0, 0.5]
        .iter()
        .map(|&dd| {
            let r = find("ics", dd, "default");
            let (tr, cost) = (num(r, t), num(r, t) / t1);
            let slack = cost * 0.5e-6 * (1.0 / tr + 1.0 / t1) + 5e-5;
            (dd, cost, num(r, conv), slack)
        })
        .collect();
    for &(dd, cost, err, slack) in &measured {
        let on_front = pts
            .iter()
            .find(|p| p["slice_distance"].as_f64() == Some(dd));
        if let Some(p) = on_front {
            let written = p["relative_cost"].as_f64().unwrap();
            assert!((written - cost).abs() <= slack, "{p} vs {cost} (± {slack})");
            assert!(
                (p["error_mad_covered"].as_f64().unwrap() - err).abs() < 1e-6,
                "{p}"
            );
        }
        if measured
            .iter()
            .any(|&(other, c, _, s)| other != dd && (c - cost).abs() <= slack + s)
        {
            continue;
        }
        let dominated = measured
            .iter()
            .any(|&(_, c, e, _)| c <= cost && e <= err && (c < cost || e < err));
        assert_eq!(
            on_front.is_some(),
            !dominated,
            "d = {dd}: {pts:?} vs {measured:?}"
        );
    }
    // The most accurate setting is never dominated.
    assert_eq!(pts[0]["slice_distance"].as_f64(), Some(0.5), "{pts:?}");

    // Report and plots.
    let md = std::fs::read_to_string(dir.join("tradeoff.md")).unwrap();
    for section in [
        "## Table 1 analogue",
        "## Figure 5 analogue",
        "## Figure 6 analogue",
        "## Stability at the extremes",
        "## What \"model only what a scene requires\" saves",
        "## What lights and RGB light buffers cost",
        "each light after the first costs",
        "## Where we agree with the paper and where not",
        "tradeoff --tiny",
    ] {
        assert!(md.contains(section), "report lacks {section}");
    }
    for f in [
        "tradeoff/error-vs-time-sphere-plane.png",
        "tradeoff/strip-sphere-plane-ics-sweep.png",
    ] {
        let bytes = std::fs::read(dir.join(f)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{f}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
