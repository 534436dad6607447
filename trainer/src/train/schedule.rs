//! The learning rate of each optimizer step (`[schedule]`: linear warm-up, then decay), and the
//! optimizer's settings as `ogd_parallel::optimizer` takes them from `[optimizer]`.

use ogd_parallel::optimizer::AdamWConfig;

use crate::config::{Decay, OptimizerConfig, ScheduleConfig};

impl From<&OptimizerConfig> for AdamWConfig {
    fn from(o: &OptimizerConfig) -> AdamWConfig {
        AdamWConfig { betas: o.betas, eps: o.eps, weight_decay: o.weight_decay, grad_clip: o.grad_clip }
    }
}

/// The learning rate at optimizer step `step` (0-based) of `total`: linear warm-up, then decay.
pub fn lr_at(opt: &OptimizerConfig, s: &ScheduleConfig, step: u64, total: u64) -> f64 {
    let lr = opt.lr;
    if step < s.warmup_steps {
        return lr * (step + 1) as f64 / s.warmup_steps as f64;
    }
    let span = total.saturating_sub(s.warmup_steps).max(1) as f64;
    let p = ((step - s.warmup_steps) as f64 / span).clamp(0.0, 1.0);
    let min = lr * s.min_lr_ratio;
    match s.decay {
        Decay::Constant => lr,
        Decay::Linear => min + (lr - min) * (1.0 - p),
        Decay::Cosine => min + (lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()),
    }
}


#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_and_decays() {
        let opt = OptimizerConfig { lr: 1.0, ..Default::default() };
        let s = ScheduleConfig { warmup_steps: 4, decay: Decay::Linear, min_lr_ratio: 0.1, ..Default::default() };
        assert_eq!(lr_at(&opt, &s, 0, 14), 0.25);
        assert_eq!(lr_at(&opt, &s, 3, 14), 1.0);
        assert!((lr_at(&opt, &s, 4, 14) - 1.0).abs() < 1e-12);
        assert!((lr_at(&opt, &s, 14, 14) - 0.1).abs() < 1e-12);
    }
}
