//! `ogd score --cases FILE.json`: RFS (and ADE) of trajectories given as JSON, on the CPU or the GPU.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use ogd_ops::rfs::{self, RaterSet, RfsFrame, Trajectory, STEPS};
use serde::{Deserialize, Serialize};

#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    /// JSON array of frames: {"id", "init_speed", "inference_trajectories", "inference_probs"?,
    /// "rater_trajectories", "rater_labels", "cluster"?}.
    #[arg(long, value_name = "FILE.json")]
    pub cases: PathBuf,
    /// Skip and count invalid cases instead of stopping at the first.
    #[arg(long)]
    pub skip_invalid: bool,
    /// Where to compute: the f64 CPU reference, or the CUDA kernel (checked against it in tests).
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::config::DeviceChoice,
}

/// A JSON number, or the NaN / Infinity / -Infinity that Python's json writes (so that such a case
/// is reported by id and field, not as a syntax error of the whole file).
#[derive(Clone, Copy, Debug)]
struct Num(f64);

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(f64),
            S(String),
        }
        match Raw::deserialize(d)? {
            Raw::N(v) => Ok(Num(v)),
            Raw::S(s) if s == NAN_TOKEN => Ok(Num(f64::NAN)),
            Raw::S(s) if s == INF_TOKEN => Ok(Num(f64::INFINITY)),
            Raw::S(s) if s == NEG_INF_TOKEN => Ok(Num(f64::NEG_INFINITY)),
            Raw::S(s) => Err(serde::de::Error::custom(format!("expected a number, found the string {s:?}"))),
        }
    }
}

const NAN_TOKEN: &str = "\u{0}NaN";
const INF_TOKEN: &str = "\u{0}Infinity";
const NEG_INF_TOKEN: &str = "\u{0}-Infinity";

/// Turn the bare NaN / Infinity / -Infinity tokens outside strings into marker strings.
fn quote_non_finite(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            out.push(c);
            rest = &rest[c.len_utf8()..];
            match (escaped, c) {
                (true, _) => escaped = false,
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => {}
            }
            continue;
        }
        let token = [("-Infinity", NEG_INF_TOKEN), ("Infinity", INF_TOKEN), ("NaN", NAN_TOKEN)]
            .into_iter()
            .find(|(t, _)| rest.starts_with(t));
        if let Some((t, marker)) = token {
            out.push('"');
            out.push_str(&marker.replace('\u{0}', "\\u0000"));
            out.push('"');
            rest = &rest[t.len()..];
        } else {
            if c == '"' {
                in_string = true;
            }
            out.push(c);
            rest = &rest[c.len_utf8()..];
        }
    }
    out
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct Case {
    id: String,
    init_speed: Num,
    inference_trajectories: Vec<Vec<[Num; 2]>>,
    #[serde(default)]
    inference_probs: Option<Vec<Num>>,
    rater_trajectories: Vec<Vec<[Num; 2]>>,
    rater_labels: Vec<Num>,
    #[serde(default)]
    cluster: Option<String>,
}

#[derive(Serialize)]
struct CaseOut {
    id: String,
    rfs: f64,
    is_fully_within_trust_region: Vec<bool>,
    /// ADE of the highest-weight candidate against the highest-rated rater trajectory.
    ade: AdeOut,
}

#[derive(Serialize)]
struct AdeOut {
    ade_3s: f64,
    ade_5s: f64,
}

#[derive(Serialize)]
struct Aggregate {
    num_frames: usize,
    num_skipped: usize,
    frame_mean: Option<f64>,
    per_cluster_mean: BTreeMap<String, f64>,
    mean_over_clusters: Option<f64>,
    ade_3s_mean: Option<f64>,
    ade_5s_mean: Option<f64>,
}

#[derive(Serialize)]
struct Output {
    cases: Vec<CaseOut>,
    aggregate: Aggregate,
}

/// A case turned into what RFS takes, or why not (naming the field).
fn to_frame(case: &Case) -> Result<RfsFrame, String> {
    let field = |f: &str, m: String| format!("field `{f}`: {m}");
    let mut candidates = Vec::with_capacity(case.inference_trajectories.len());
    for (i, c) in case.inference_trajectories.iter().enumerate() {
        if c.len() != STEPS {
            return Err(field("inference_trajectories", format!("candidate {i} has {} points, expected {STEPS}", c.len())));
        }
        let t: Trajectory = std::array::from_fn(|k| [c[k][0].0, c[k][1].0]);
        candidates.push(t);
    }
    let probs = match &case.inference_probs {
        Some(p) => p.iter().map(|n| n.0).collect(),
        None => vec![1.0; candidates.len()],
    };
    let raters: Vec<Vec<[f64; 2]>> = case.rater_trajectories.iter().map(|r| r.iter().map(|p| [p[0].0, p[1].0]).collect()).collect();
    let labels: Vec<f64> = case.rater_labels.iter().map(|n| n.0).collect();
    if let Some((p, l)) = labels.iter().enumerate().find(|(_, l)| !l.is_finite()) {
        return Err(field("rater_labels", format!("label {p} is {l}")));
    }
    let set = RaterSet::new(&raters, &labels).map_err(|e| e.to_string())?;
    RfsFrame::new(candidates, probs, set, case.init_speed.0).map_err(|e| e.to_string())
}

pub fn run(args: &ScoreArgs) -> anyhow::Result<()> {
    let _span = tracing::info_span!("score", cases = %args.cases.display()).entered();
    let text = std::fs::read_to_string(&args.cases).with_context(|| format!("reading {}", args.cases.display()))?;
    let values: Vec<serde_json::Value> = serde_json::from_str(&quote_non_finite(&text))
        .with_context(|| format!("{}: expected a JSON array of frames", args.cases.display()))?;
    let mut frames = Vec::new();
    let mut kept = Vec::new();
    let mut skipped = 0usize;
    for (index, v) in values.into_iter().enumerate() {
        let id = v.get("id").and_then(|i| i.as_str()).map(|s| format!("{s:?}")).unwrap_or_else(|| format!("#{index} (no id)"));
        let parsed = serde_path_to_error::deserialize::<_, Case>(v)
            .map_err(|e| format!("field `{}`: {}", e.path(), e.inner()))
            .and_then(|case| to_frame(&case).map(|f| (case, f)));
        match parsed {
            Ok((case, frame)) => {
                kept.push(case);
                frames.push(frame);
            }
            Err(e) if args.skip_invalid => {
                tracing::warn!("skipping case {id}: {e}");
                skipped += 1;
            }
            Err(e) => bail!("{}: case {id}: {e} (--skip-invalid skips such cases)", args.cases.display()),
        }
    }
    let scores = match args.device.resolve("--device")? {
        tch::Device::Cuda(d) => ogd_ops::rfs::rfs_batch_cuda(&frames, d).context("scoring on the GPU")?,
        _ => frames.iter().map(rfs::rfs_frame).collect::<Vec<_>>(),
    };
    let mut cases = Vec::with_capacity(kept.len());
    let mut tally = rfs::Tally::default();
    for ((case, frame), score) in kept.iter().zip(&frames).zip(&scores) {
        let top = (0..frame.candidates.len()).fold(0, |b, i| if frame.probs[i] > frame.probs[b] { i } else { b });
        let a = rfs::ade(&frame.candidates[top], rfs::best_rated(&frame.raters));
        tally.add(Some(score.rfs), Some(a), case.cluster.as_deref());
        cases.push(CaseOut {
            id: case.id.clone(),
            rfs: score.rfs,
            is_fully_within_trust_region: score.inside.clone(),
            ade: AdeOut { ade_3s: a.ade_3s, ade_5s: a.ade_5s },
        });
    }
    let aggregate = Aggregate {
        num_frames: cases.len(),
        num_skipped: skipped,
        frame_mean: tally.frame_mean(),
        per_cluster_mean: tally.per_cluster_mean(),
        mean_over_clusters: tally.mean_over_clusters(),
        ade_3s_mean: tally.ade_mean().map(|a| a.ade_3s),
        ade_5s_mean: tally.ade_mean().map(|a| a.ade_5s),
    };
    tracing::info!(frames = aggregate.num_frames, skipped, "scored");
    println!("{}", serde_json::to_string_pretty(&Output { cases, aggregate })?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_non_finite_tokens_become_markers() {
        let t = quote_non_finite(r#"[NaN, -Infinity, "NaN \" Infinity", Infinity]"#);
        let v: Vec<serde_json::Value> = serde_json::from_str(&t).unwrap();
        let nums: Vec<Num> = v.iter().filter(|x| x.as_str().is_some_and(|s| s.starts_with('\u{0}'))).map(|x| serde_json::from_value(x.clone()).unwrap()).collect();
        assert!(nums[0].0.is_nan() && nums[1].0 == f64::NEG_INFINITY && nums[2].0 == f64::INFINITY);
        assert_eq!(v[2], "NaN \" Infinity");
    }
}
