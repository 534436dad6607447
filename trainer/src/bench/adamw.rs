//! `ogd bench adamw`: the optimizer-offload step on the host. ogd's one-pass threaded AdamW
//! (`ogd_ops::adamw::step_host`) beside tch's AdamW (libtorch's `torch::optim::AdamW`) and the tch
//! composite over the same flat f32 buffers, at the trainable size of LoRA r=16 on every linear of
//! Qwen2.5-7B (40.4M values); elements/s, and how far the parameters end from torch's.

use std::time::Instant;

use anyhow::Context;
use ogd_ops::adamw::{step_composite, step_host_tensors, AdamW};
use tch::{Device, Kind, Tensor};

#[derive(clap::Args, Debug)]
pub struct AdamWBenchArgs {
    /// Values in the flat buffers (default: LoRA r=16 on all seven linears of Qwen2.5-7B's 28 layers).
    #[arg(long, default_value_t = 40_370_176)]
    pub numel: i64,
    /// Timed steps per implementation (after one warm-up step).
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// CPU threads for all three [default: libtorch's]
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also write the results as JSON here.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
}

const LR: f64 = 1e-3;
const WD: f64 = 0.01;

fn hyper(step: i32) -> AdamW {
    AdamW { lr: LR, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: WD, step, grad_scale: 1.0 }
}

/// Median seconds of `f` over `steps` calls after one warm-up.
fn median_s(steps: usize, mut f: impl FnMut(i32) -> anyhow::Result<()>) -> anyhow::Result<f64> {
    f(1)?;
    let mut t = Vec::with_capacity(steps);
    for s in 0..steps {
        let t0 = Instant::now();
        f(s as i32 + 2)?;
        t.push(t0.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

pub fn run(a: &AdamWBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.numel > 0 && a.steps > 0, "--numel and --steps must be positive");
    if let Some(t) = a.threads {
        tch::set_num_threads(t as i32);
    }
    let threads = tch::get_num_threads().max(1) as usize;
    let n = a.numel;
    let key = ogd_ops::rng::Key::new(11);
    let p0 = ogd_ops::rng::normal(key.fold(0), &[n], Kind::Float, Device::Cpu)?;
    let grad = ogd_ops::rng::normal(key.fold(1), &[n], Kind::Float, Device::Cpu)? * 1e-2;
    let zeros = || Tensor::zeros([n], (Kind::Float, Device::Cpu));
    println!("AdamW on the host: {n} f32 values, {threads} threads, {} timed steps each", a.steps);

    // libtorch's AdamW over one variable holding the buffer, its gradient set once.
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let var = vs.root().var_copy("p", &p0);
    let mut torch_opt = tch::nn::OptimizerConfig::build(tch::nn::AdamW { beta1: 0.9, beta2: 0.999, wd: WD, eps: 1e-8, amsgrad: false }, &vs, LR)?;
    // A backward makes the gradient tensor; then it is overwritten with ours.
    (&var * 0.0).sum(Kind::Float).backward();
    tch::no_grad(|| var.grad().copy_(&grad));
    let torch_s = median_s(a.steps, |_| {
        torch_opt.step();
        Ok(())
    })?;

    let (mut p, mut m, mut v) = (p0.copy(), zeros(), zeros());
    let host_s = median_s(a.steps, |s| Ok(step_host_tensors(&mut p, &mut m, &mut v, &grad, &hyper(s), threads)?))?;
    let (mut pc, mut mc, mut vc) = (p0.copy(), zeros(), zeros());
    let composite_s = median_s(a.steps, |s| Ok(step_composite(&mut pc, &mut mc, &mut vc, &grad, &hyper(s))?))?;

    // Same start, same gradient, the same number of steps: how far from torch's parameters.
    let rel = |x: &Tensor, y: &Tensor| -> anyhow::Result<f64> { Ok(f64::try_from((x - y).abs().max())? / f64::try_from(y.abs().max())?) };
    let vs_torch = rel(&p, &var.detach()).context("comparing with torch's AdamW")?;
    let vs_composite = rel(&p, &pc)?;
    let gelem = |s: f64| n as f64 / s / 1e9;
    println!("{:<36} {:>10} {:>14} {:>10}", "implementation", "ms/step", "Gelements/s", "speed-up");
    for (name, s) in [("tch AdamW (torch::optim::AdamW)", torch_s), ("tch composite (ogd's GPU path)", composite_s), ("ogd host AdamW (one pass, threaded)", host_s)] {
        println!("{name:<36} {:>10.2} {:>14.3} {:>9.2}x", s * 1e3, gelem(s), torch_s / s);
    }
    println!("parameters after {} steps: ogd host vs torch's AdamW {vs_torch:.2e}, vs the composite {vs_composite:.2e} (max |diff| / max |p|)", a.steps + 1);
    if let Some(path) = &a.json {
        let j = serde_json::json!({
            "numel": n, "threads": threads, "steps": a.steps,
            "torch_adamw_ms": torch_s * 1e3, "composite_ms": composite_s * 1e3, "ogd_host_ms": host_s * 1e3,
            "speedup_vs_torch": torch_s / host_s, "max_rel_diff_vs_torch": vs_torch, "max_rel_diff_vs_composite": vs_composite,
        });
        std::fs::write(path, serde_json::to_string_pretty(&j)?).with_context(|| format!("writing {}", path.display()))?;
    }
    anyhow::ensure!(vs_torch < 1e-6 && vs_composite < 1e-6, "ogd's host AdamW left the parameters {vs_torch:.2e} from torch's and {vs_composite:.2e} from the composite's (more than 1e-6)");
    Ok(())
}
