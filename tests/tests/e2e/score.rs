//! `ogd score` against the official RFS code's outputs (fixtures made by scripts/reference/rfs_fixtures.py).

use ogd_tests::{ogd, Scratch};
use serde_json::Value;

fn fixtures() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn score(cases: &std::path::Path, extra: &[&str]) -> (bool, Value, String) {
    let mut args = vec!["score", "--cases", cases.to_str().unwrap()];
    args.extend_from_slice(extra);
    let out = ogd(&args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let json = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (out.status.success(), json, stderr)
}

#[test]
fn matches_the_official_metric() {
    let (ok, got, err) = score(&fixtures().join("rfs_cases.json"), &[]);
    assert!(ok, "{err}");
    let expected: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(fixtures().join("rfs_expected.json")).unwrap()).unwrap();
    let cases = got["cases"].as_array().unwrap();
    assert_eq!(cases.len(), expected.len());
    for (g, e) in cases.iter().zip(&expected) {
        assert_eq!(g["id"], e["id"]);
        let (a, b) = (g["rfs"].as_f64().unwrap(), e["rfs"].as_f64().unwrap());
        assert!((a - b).abs() <= 1e-12 * b.abs(), "{}: {a} vs official {b}", e["id"]);
        assert_eq!(g["is_fully_within_trust_region"], e["is_fully_within_trust_region"], "{}", e["id"]);
    }
    // Aggregates: mean over frames, and the unweighted mean of the per-cluster means.
    let agg = &got["aggregate"];
    let mean: f64 = expected.iter().map(|e| e["rfs"].as_f64().unwrap()).sum::<f64>() / expected.len() as f64;
    assert!((agg["frame_mean"].as_f64().unwrap() - mean).abs() < 1e-12);
    let clusters = agg["per_cluster_mean"].as_object().unwrap();
    assert_eq!(clusters.len(), 4);
    let over: f64 = clusters.values().map(|v| v.as_f64().unwrap()).sum::<f64>() / 4.0;
    assert!((agg["mean_over_clusters"].as_f64().unwrap() - over).abs() < 1e-12);
    assert_eq!(agg["num_frames"], 300);
}

fn straight(step: f64, n: usize) -> String {
    let pts: Vec<String> = (1..=n).map(|t| format!("[{}, 0.0]", step * t as f64)).collect();
    format!("[{}]", pts.join(", "))
}

fn case(id: &str, cand: &str, labels: &str) -> String {
    format!(
        r#"{{"id": "{id}", "init_speed": 8.0, "inference_trajectories": [{cand}], "rater_trajectories": [{}], "rater_labels": {labels}}}"#,
        straight(2.0, 20)
    )
}

#[test]
fn bad_cases_name_id_and_field_or_are_skipped() {
    let dir = Scratch::new("score-bad-cases");
    let good = case("good", &straight(2.0, 20), "[10.0]");
    let short = case("short", &straight(2.0, 19), "[10.0]");
    let unrated = case("unrated", &straight(2.0, 20), "[-1.0]");
    let nan = case("nan", &straight(2.0, 20).replacen("4, 0.0", "4, NaN", 1), "[10.0]");
    let no_raters = r#"{"id": "none", "init_speed": 1.0, "inference_trajectories": [], "rater_trajectories": [], "rater_labels": []}"#;
    for (bad, id, field) in [
        (&short, "short", "inference_trajectories"),
        (&unrated, "unrated", "rater_labels"),
        (&nan, "nan", "inference_trajectories"),
        (&no_raters.to_string(), "none", "rater_trajectories"),
    ] {
        let p = dir.file("bad.json", &format!("[{good}, {bad}]"));
        let (ok, _, err) = score(&p, &[]);
        assert!(!ok, "{bad}");
        assert!(err.contains(&format!("case \"{id}\"")) && err.contains(field), "{field}: {err}");
    }
    let p = dir.file("mixed.json", &format!("[{good}, {short}, {unrated}, {nan}, {no_raters}]"));
    let (ok, got, err) = score(&p, &["--skip-invalid"]);
    assert!(ok, "{err}");
    assert_eq!(got["aggregate"]["num_frames"], 1);
    assert_eq!(got["aggregate"]["num_skipped"], 4);
    assert_eq!(got["cases"][0]["rfs"], 10.0);
}
