//! `ogd data synth` and `ogd data inspect`: round trips, another implementation's records, corruption.

use std::path::{Path, PathBuf};

use ogd_data::synth::{synth_frame, SynthOptions};
use ogd_tests::{ogd, Scratch};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn tmp(name: &str) -> Scratch {
    Scratch::new(&format!("data-test-{name}"))
}

fn inspect(args: &[&str]) -> (bool, Vec<Value>, String) {
    let mut a = vec!["data", "inspect", "--json"];
    a.extend_from_slice(args);
    let out = ogd(&a).output().unwrap();
    let frames = String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    (out.status.success(), frames, String::from_utf8_lossy(&out.stderr).into_owned())
}

/// f32 values as ogd prints them, read back as f32.
fn f32s(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

#[test]
fn decodes_records_written_by_python_protobuf() {
    let (ok, frames, err) = inspect(&[fixtures().join("e2ed_python.tfrecord").to_str().unwrap()]);
    assert!(ok, "{err}");
    let want: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(fixtures().join("e2ed_python.json")).unwrap()).unwrap();
    assert_eq!(frames.len(), want.len());
    for (g, w) in frames.iter().zip(&want) {
        let note = &w["encoding"];
        assert_eq!(g["name"], w["name"], "{note}");
        assert_eq!(g["intent"], w["intent"], "{note}");
        assert_eq!(g["cameras"], w["cameras"], "{note}");
        for k in ["x", "y", "vx", "vy", "ax", "ay"] {
            assert_eq!(f32s(&g["past"][k]), f32s(&w["past"][k]), "past.{k} {note}");
        }
        for k in ["x", "y"] {
            assert_eq!(f32s(&g["future"][k]), f32s(&w["future"][k]), "future.{k} {note}");
        }
        for (gr, wr) in g["raters"].as_array().unwrap().iter().zip(w["raters"].as_array().unwrap()) {
            assert_eq!(f32s(&gr["x"]), f32s(&wr["x"]), "{note}");
            assert_eq!(gr["score"].as_f64().map(|s| s as f32), wr["score"].as_f64().map(|s| s as f32), "{note}");
        }
    }
}

#[test]
fn synth_then_inspect_reproduces_the_world() {
    let dir = tmp("synth");
    let out = ogd(&["data", "synth", "--out", dir.to_str().unwrap(), "--frames", "5", "--seed", "11", "--split", "val", "--width", "64", "--height", "48", "--frames-per-shard", "2"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let glob = format!("{}/val_*", dir.display());
    let (ok, frames, err) = inspect(&[&glob]);
    assert!(ok, "{err}");
    assert_eq!(frames.len(), 5);
    let opts = SynthOptions { seed: 11, width: 64, height: 48, jpeg_quality: 90, rated: true, world: ogd_data::synth::World::Plain };
    for (i, g) in frames.iter().enumerate() {
        let (f, _) = synth_frame(&opts, i as u64);
        assert_eq!(g["name"], f.name.as_str());
        assert_eq!(g["intent"], f.intent().name());
        assert_eq!(f32s(&g["past"]["x"]), f.past.pos_x);
        assert_eq!(f32s(&g["past"]["vy"]), f.past.vel_y);
        assert_eq!(f32s(&g["past"]["ay"]), f.past.accel_y);
        assert_eq!(f32s(&g["future"]["y"]), f.future.pos_y);
        let raters = g["raters"].as_array().unwrap();
        assert_eq!(raters.len(), 3);
        for (r, p) in raters.iter().zip(&f.preference) {
            assert_eq!(f32s(&r["x"]), p.pos_x);
            assert_eq!(r["score"].as_f64().map(|s| s as f32), p.preference_score);
        }
        let cams: Vec<(&str, u64, u64)> = g["cameras"].as_array().unwrap().iter().map(|c| (c["name"].as_str().unwrap(), c["width"].as_u64().unwrap(), c["height"].as_u64().unwrap())).collect();
        assert_eq!(cams, vec![("FRONT", 64, 48), ("FRONT_LEFT", 64, 48), ("FRONT_RIGHT", 64, 48), ("SIDE_LEFT", 64, 48), ("SIDE_RIGHT", 64, 48)]);
    }
    // Running again keeps the finished shards (resumable, nothing rewritten).
    let before: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().metadata().unwrap().modified().unwrap()).collect();
    assert!(ogd(&["data", "synth", "--out", dir.to_str().unwrap(), "--frames", "5", "--seed", "11", "--split", "val", "--width", "64", "--height", "48", "--frames-per-shard", "2"]).status().unwrap().success());
    let after: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().metadata().unwrap().modified().unwrap()).collect();
    assert_eq!(before, after);
}

#[test]
fn corrupt_records_are_reported_with_file_and_offset() {
    let src = fixtures().join("e2ed_python.tfrecord");
    let bytes = std::fs::read(&src).unwrap();
    let first_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let second = 12 + first_len + 4;
    let dir = tmp("corrupt");
    let cases: Vec<(&str, Vec<u8>, usize, &str)> = vec![
        ("flipped", { let mut b = bytes.clone(); b[second + 12 + 30] ^= 0x08; b }, second, "data CRC mismatch"),
        ("truncated", bytes[..bytes.len() - 10].to_vec(), second, "truncated record"),
        ("badlen", { let mut b = bytes.clone(); b[second + 1] ^= 0x01; b }, second, "length CRC mismatch"),
    ];
    for (name, data, offset, what) in cases {
        let p = dir.join(format!("{name}.tfrecord"));
        std::fs::write(&p, data).unwrap();
        let (ok, frames, err) = inspect(&[p.to_str().unwrap()]);
        assert!(!ok, "{name}");
        assert!(err.contains(p.to_str().unwrap()) && err.contains(&format!("offset {offset}")) && err.contains(what), "{name}: {err}");
        assert_eq!(frames.len(), 1, "{name}: the first record is printed before the error");
        // With --skip-corrupt the reader counts it and goes on (to the next file here).
        let (ok, frames, err) = inspect(&["--skip-corrupt", p.to_str().unwrap(), src.to_str().unwrap()]);
        assert!(ok, "{name}: {err}");
        assert_eq!(frames.len(), 3, "{name}");
        assert!(err.contains("1 corrupt records skipped"), "{name}: {err}");
    }
}
