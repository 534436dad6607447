//! Where a step's time goes, as the benches and `run.phases` print it: the phases that
//! `ogd_ops::phases` recorded as a table (ms per step, share, calls, TFLOP/s against the card's peak
//! where [`PhaseFlops`] rates the phase), and the card's name the reports carry. Shared by the benches
//! and the step loop, and importing neither.

use std::time::Instant;

use ogd_ops::cuda::Gpu;
use tch::Device;

/// Per-step model FLOPs of the phases a breakdown rates against the card's peak, by phase name
/// (the last part of its path): "attention" and "mlp" (forward, or the backward's recompute), "grad"
/// (the layers' backward), "loss".
#[derive(Debug, Clone, Copy, Default)]
pub struct PhaseFlops {
    pub attention: f64,
    pub mlp: f64,
    pub grad: f64,
    pub loss: f64,
}

impl PhaseFlops {
    /// A Qwen2 decoder's forward attention (projections + causal attention as `model::step_flops`
    /// counts it), MLP and layer backward for `tokens` in sequences of `seq`; `loss_flops` for the head.
    pub fn qwen2(cfg: &ogd_models::qwen2::Qwen2Config, tokens: f64, seq: f64, loss_flops: f64) -> PhaseFlops {
        let (h, i, l) = (cfg.hidden_size as f64, cfg.intermediate_size as f64, cfg.num_hidden_layers as f64);
        let (q, kv) = ((cfg.num_attention_heads * cfg.head_dim()) as f64, (cfg.kv_heads() * cfg.head_dim()) as f64);
        let proj = 2.0 * tokens * l * (h * q + 2.0 * h * kv + q * h);
        let attention = proj + 2.0 * tokens * l * seq * q;
        let mlp = 2.0 * tokens * l * 3.0 * h * i;
        // Frozen base: the input gradients only (one forward's matmuls), attention's backward twice its forward.
        let grad = proj + mlp + 4.0 * tokens * l * seq * q;
        PhaseFlops { attention, mlp, grad, loss: loss_flops }
    }

    fn of(&self, path: &str) -> Option<f64> {
        let v = match path.rsplit('/').next()? {
            "attention" => self.attention,
            "mlp" => self.mlp,
            "grad" => self.grad,
            "loss" => self.loss,
            _ => return None,
        };
        (v > 0.0).then_some(v)
    }
}

/// `steps` more steps with [`ogd_ops::phases`] recording: prints where a step's time goes (ms per
/// step, share of the phased step, TFLOP/s and share of the card's peak where `flops` rates the
/// phase) and returns it for the JSON report. Run after the timed steps: the synchronised edges slow
/// the step down.
pub fn phase_breakdown(dev: Device, steps: usize, flops: PhaseFlops, mut step: impl FnMut() -> anyhow::Result<f64>) -> anyhow::Result<serde_json::Value> {
    let cuda = match dev {
        Device::Cuda(d) => Some(d),
        _ => None,
    };
    ogd_ops::phases::enable(cuda);
    let t = Instant::now();
    let ran = (|| -> anyhow::Result<()> {
        for _ in 0..steps.max(1) {
            ogd_ops::phases::phase("step", &mut step)?;
        }
        Ok(())
    })();
    let wall = t.elapsed().as_secs_f64() / steps.max(1) as f64;
    let rows = ogd_ops::phases::take();
    ran?;
    breakdown_table(&card_name(dev)?, steps, wall, &rows, flops)
}

/// The card's name as the reports give it ("cpu" off CUDA).
pub fn card_name(dev: Device) -> anyhow::Result<String> {
    Ok(match dev {
        Device::Cuda(d) => Gpu::get(d)?.name()?,
        _ => "cpu".into(),
    })
}

/// Print `rows` (what [`ogd_ops::phases::take`] returned after `steps` steps of `wall` seconds each)
/// as a table to stderr and return it as JSON: ms per step, share of the phased step, calls, and
/// TFLOP/s with the share of the card's peak where `flops` rates the phase.
pub fn breakdown_table(card: &str, steps: usize, wall: f64, rows: &[(String, f64, u64)], flops: PhaseFlops) -> anyhow::Result<serde_json::Value> {
    let peak = (card.contains("H100") || card.contains("H200")).then_some(989e12);
    let n = steps.max(1) as f64;
    eprintln!("where a step goes ({card}, {steps} phased step(s), each edge synchronised; {:.1} ms a phased step):", 1e3 * wall);
    eprintln!("{:<44} {:>10} {:>7} {:>8} {:>9} {:>7}", "phase", "ms/step", "share", "calls", "TFLOP/s", "of peak");
    let mut out = Vec::new();
    let mut row = |path: &str, secs: f64, calls: f64| {
        let ms = 1e3 * secs / n;
        let rate = flops.of(path).map(|f| f / (secs / n));
        let depth = path.matches('/').count();
        let name = format!("{}{}", "  ".repeat(depth), path.rsplit('/').next().unwrap_or(path));
        let (tf, of) = match (rate, peak) {
            (Some(r), Some(p)) => (format!("{:.0}", r / 1e12), format!("{:.0}%", 100.0 * r / p)),
            (Some(r), None) => (format!("{:.2}", r / 1e12), String::new()),
            _ => (String::new(), String::new()),
        };
        eprintln!("{name:<44} {ms:>10.2} {:>6.1}% {:>8} {tf:>9} {of:>7}", 100.0 * ms / (1e3 * wall), calls / n);
        out.push(serde_json::json!({"phase": path, "ms_per_step": ms, "calls_per_step": calls / n, "tflops": rate.map(|r| r / 1e12)}));
    };
    for (path, secs, calls) in rows {
        row(path, *secs, *calls as f64);
    }
    Ok(serde_json::json!({"phased_step_ms": 1e3 * wall, "phases": out}))
}
