//! The distillation loss of the student (paper section 3.2) over the reasoning tokens:
//!
//!   λ_logit · CE(student logits, teacher tokens)
//! + λ_kl    · T² · KL(teacher top-k ‖ student)       (optional, from cached top-k logits)
//! + λ_embed · ‖P(h_student) − h_teacher‖² / H_teacher
//!
//! each summed over tokens and divided by `normalizer` (the reasoning tokens of the whole global
//! batch, so gradient accumulation gives the gradient of the global mean).
//!
//! The logit terms are computed in chunks of tokens, each chunk's forward and backward at once: the
//! [tokens × vocab] logits (151,674 wide for InternVL3) exist one chunk at a time, and the gradient at
//! the hidden states is joined to autograd with [`crate::kernels::attach_grad`], the mechanism our
//! CUDA losses use. [`distill_loss_naive`] is the whole-logits reference the tests compare against.
//!
//! Choices (docs/losses.md): the top-k KL renormalises the teacher over its k cached tokens and
//! compares with the student's full-vocabulary log-probabilities at those tokens; the embedding term
//! is the paper's squared L2 norm divided by the teacher's hidden size, so λ_embed does not depend on it.

use tch::{Kind, Tensor};

use crate::kernels::attach_grad;
use crate::{OpsError, Result};

/// The λs of the loss and the KL temperature.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistillWeights {
    #[serde(default = "one")]
    pub logit: f64,
    #[serde(default)]
    pub kl: f64,
    #[serde(default = "one")]
    pub embed: f64,
    #[serde(default = "one")]
    pub temperature: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for DistillWeights {
    fn default() -> Self {
        DistillWeights { logit: 1.0, kl: 0.0, embed: 1.0, temperature: 1.0 }
    }
}

/// What the teacher cache gives for N reasoning tokens.
pub struct TeacherTargets<'a> {
    /// [N] int64: the teacher's tokens (the labels).
    pub tokens: &'a Tensor,
    /// [N, H_t]: the teacher's last hidden states; None skips the embedding term.
    pub hidden: Option<&'a Tensor>,
    /// ([N, k] int64 ids, [N, k] logits) of the teacher's top k; None skips the KL term.
    pub top_k: Option<(&'a Tensor, &'a Tensor)>,
}

/// The loss: `total` is differentiable (w.r.t. the student's hidden states and whatever made
/// `embed_student`); the parts are tensors (reading them syncs, so the caller decides when).
pub struct DistillLoss {
    pub total: Tensor,
    /// Σ CE / normalizer (before λ).
    pub logit: Tensor,
    /// Σ T²·KL / normalizer (before λ); zero when the KL term is off.
    pub kl: Tensor,
    /// Σ ‖·‖²/H_t / normalizer (before λ); zero without teacher hidden states.
    pub embed: Tensor,
}

fn check(h: &Tensor, lm_head: &Tensor, t: &TeacherTargets, embed_student: Option<&Tensor>) -> Result<()> {
    let bad = |name, expected: String, found: &Tensor| Err(OpsError::Tensor { name, expected, found: format!("{:?} {:?}", found.size(), found.kind()) });
    let hs = h.size();
    if hs.len() != 2 {
        return bad("student hidden", "[tokens, hidden]".into(), h);
    }
    let n = hs[0];
    if lm_head.size().len() != 2 || lm_head.size()[1] != hs[1] {
        return bad("lm_head", format!("[vocab, {}]", hs[1]), lm_head);
    }
    if t.tokens.size() != [n] || t.tokens.kind() != Kind::Int64 {
        return bad("teacher tokens", format!("[{n}] int64"), t.tokens);
    }
    if let Some((ids, logits)) = t.top_k {
        if ids.size().len() != 2 || ids.size()[0] != n || ids.kind() != Kind::Int64 {
            return bad("teacher top-k ids", format!("[{n}, k] int64"), ids);
        }
        if logits.size() != ids.size() {
            return bad("teacher top-k logits", format!("{:?}", ids.size()), logits);
        }
    }
    match (t.hidden, embed_student) {
        (Some(ht), Some(es)) if es.size() != ht.size() => bad("projected student hidden", format!("{:?} (the teacher's)", ht.size()), es),
        (Some(ht), _) if ht.size().len() != 2 || ht.size()[0] != n => bad("teacher hidden", format!("[{n}, H_t]"), ht),
        (Some(_), None) => Err(OpsError::Tensor { name: "projected student hidden", expected: "a tensor when teacher hidden states are given".into(), found: "none".into() }),
        _ => Ok(()),
    }
}

/// CE and KL sums of one block of logits [n, V] (f32).
fn logit_terms(logits: &Tensor, tokens: &Tensor, top_k: Option<(&Tensor, &Tensor)>, temperature: f64, with_kl: bool) -> Result<(Tensor, Tensor)> {
    let logp = logits.f_log_softmax(-1, Kind::Float)?;
    let ce = logp.f_gather(1, &tokens.f_unsqueeze(1)?, false)?.f_sum(Kind::Float)?.f_neg()?;
    let kl = match top_k {
        Some((ids, t_logits)) if with_kl => {
            let t_logp = (t_logits.f_to_kind(Kind::Float)? / temperature).f_log_softmax(-1, Kind::Float)?;
            let s_logp = if temperature == 1.0 { logp } else { (logits / temperature).f_log_softmax(-1, Kind::Float)? };
            let s_at = s_logp.f_gather(1, ids, false)?;
            (t_logp.f_exp()? * (&t_logp - s_at)).f_sum(Kind::Float)? * (temperature * temperature)
        }
        _ => Tensor::f_zeros([], (Kind::Float, logits.device()))?,
    };
    Ok((ce, kl))
}

fn embed_term(embed_student: Option<&Tensor>, hidden: Option<&Tensor>) -> Result<Tensor> {
    Ok(match (embed_student, hidden) {
        (Some(es), Some(ht)) => {
            let d = (es.f_to_kind(Kind::Float)? - ht.f_to_kind(Kind::Float)?).f_square()?;
            d.f_sum(Kind::Float)? / ht.size()[1] as f64
        }
        _ => Tensor::f_zeros([], (Kind::Float, embed_student.map(|t| t.device()).unwrap_or(tch::Device::Cpu)))?,
    })
}

fn logits_of(h: &Tensor, lm_head: &Tensor) -> Result<Tensor> {
    // The matmul in the model's dtype (as the model's head runs), the softmax in f32.
    Ok(h.f_linear::<Tensor>(lm_head, None)?.f_to_kind(Kind::Float)?)
}

/// The loss with logits made `chunk` tokens at a time. `h`: [N, H_s] final hidden states of the
/// reasoning tokens; `lm_head`: [V, H_s] (frozen); `embed_student`: P(h) [N, H_t] when the teacher
/// hidden states are given.
pub fn distill_loss(h: &Tensor, lm_head: &Tensor, embed_student: Option<&Tensor>, t: &TeacherTargets, w: &DistillWeights, chunk: i64, normalizer: f64) -> Result<DistillLoss> {
    check(h, lm_head, t, embed_student)?;
    if chunk < 1 || normalizer <= 0.0 {
        return Err(OpsError::Tensor { name: "distill loss settings", expected: "chunk >= 1 and normalizer > 0".into(), found: format!("chunk {chunk}, normalizer {normalizer}") });
    }
    let n = h.size()[0];
    let with_kl = w.kl != 0.0;
    let hd = h.f_detach()?;
    let lm = lm_head.f_detach()?;
    let grad = Tensor::f_zeros_like(&hd)?;
    let mut ce_sum = Tensor::f_zeros([], (Kind::Float, h.device()))?;
    let mut kl_sum = Tensor::f_zeros([], (Kind::Float, h.device()))?;
    let mut start = 0;
    while start < n {
        let len = chunk.min(n - start);
        let hc = hd.f_narrow(0, start, len)?.f_detach()?.set_requires_grad(true);
        let tok = t.tokens.f_narrow(0, start, len)?;
        let top = match t.top_k {
            Some((ids, lg)) => Some((ids.f_narrow(0, start, len)?, lg.f_narrow(0, start, len)?)),
            None => None,
        };
        let (ce, kl) = logit_terms(&logits_of(&hc, &lm)?, &tok, top.as_ref().map(|(a, b)| (a, b)), w.temperature, with_kl)?;
        let part = &ce * (w.logit / normalizer) + &kl * (w.kl / normalizer);
        if h.requires_grad() {
            let g = Tensor::f_run_backward(&[&part], &[&hc], false, false)?;
            grad.f_narrow(0, start, len)?.f_copy_(&g[0])?;
        }
        ce_sum += ce.f_detach()?;
        kl_sum += kl.f_detach()?;
        start += len;
    }
    let logit = ce_sum / normalizer;
    let kl = kl_sum / normalizer;
    let logit_value = &logit * w.logit + &kl * w.kl;
    let logit_total = if h.requires_grad() { attach_grad(h, &logit_value, &grad)? } else { logit_value };
    let embed = embed_term(embed_student, t.hidden)? / normalizer;
    let total = logit_total + &embed * w.embed;
    Ok(DistillLoss { total, logit, kl, embed: embed.f_detach()? })
}

/// The same loss from the whole [N, V] logits under plain autograd: the reference for the tests and
/// the GPU check.
pub fn distill_loss_naive(h: &Tensor, lm_head: &Tensor, embed_student: Option<&Tensor>, t: &TeacherTargets, w: &DistillWeights, normalizer: f64) -> Result<DistillLoss> {
    check(h, lm_head, t, embed_student)?;
    let (ce, kl) = logit_terms(&logits_of(h, lm_head)?, t.tokens, t.top_k, w.temperature, w.kl != 0.0)?;
    let (logit, kl) = (ce / normalizer, kl / normalizer);
    let embed = embed_term(embed_student, t.hidden)? / normalizer;
    let total = &logit * w.logit + &kl * w.kl + &embed * w.embed;
    Ok(DistillLoss { total, logit: logit.f_detach()?, kl: kl.f_detach()?, embed: embed.f_detach()? })
}

/// ‖a − b‖ / ‖b‖ in f32 (norms over all elements: one stray bf16 rounding does not dominate).
fn rel_err(a: &Tensor, b: &Tensor) -> Result<f64> {
    let (a, b) = (a.f_to_kind(Kind::Float)?, b.f_to_kind(Kind::Float)?);
    let d = f64::try_from((&a - &b).f_norm()?)?;
    Ok(d / f64::try_from(b.f_norm()?)?.max(1e-30))
}

/// How one quantity of the chunked loss compares: with the whole-logits loss in the same dtype, and
/// both with the whole-logits loss in f32 on the same inputs (‖x − y‖ / ‖y‖ each).
#[derive(Debug, Clone, Copy)]
pub struct Agreement {
    pub name: &'static str,
    pub vs_whole: f64,
    pub chunked_vs_f32: f64,
    pub whole_vs_f32: f64,
}

impl Agreement {
    /// Chunking costs no accuracy: the chunked value equals the whole-logits one within 1e-3, or is
    /// no further (25% slack) from the f32 value than whole logits in the same dtype are. (In bf16 on
    /// a GPU cuBLAS picks other kernels for a 64-token chunk than for 300 tokens, so the two bf16
    /// results differ by bf16 rounding, about 3e-3 for dL/dh, while each is as close to f32.)
    pub fn ok(&self) -> bool {
        self.vs_whole <= 1e-3 || self.chunked_vs_f32 <= 1.25 * self.whole_vs_f32
    }
}

/// The chunked loss at each of `chunks` against the whole-logits one on random inputs of these
/// shapes, in `kind` on `device` (lm_head [vocab, hs], N tokens, teacher hidden ht, top-k 8, every
/// term on), and both against the whole-logits loss in f32: the total, each part, dL/dh and dL/dP,
/// per chunk size. `ogd bench distill` runs it first on the GPU with the real sizes; the tests run it
/// in bf16 on the CPU. The whole-logits runs are made once for all chunk sizes.
pub fn chunked_vs_naive(device: tch::Device, kind: Kind, hs: i64, ht: i64, vocab: i64, n: i64, chunks: &[i64]) -> Result<Vec<(i64, Vec<Agreement>)>> {
    tch::manual_seed(11);
    let lm = Tensor::f_randn([vocab, hs], (kind, device))? * 0.02;
    let tokens = Tensor::f_randint(vocab, [n], (Kind::Int64, device))?;
    let teacher = Tensor::f_randn([n, ht], (kind, device))?;
    let top_ids = Tensor::f_randint(vocab, [n, 8], (Kind::Int64, device))?;
    let top_logits = Tensor::f_randn([n, 8], (Kind::Float, device))? * 3.0;
    let h0 = Tensor::f_randn([n, hs], (kind, device))?;
    let p0 = Tensor::f_randn([ht, hs], (kind, device))? / (hs as f64).sqrt();
    let w = DistillWeights { logit: 1.0, kl: 0.5, embed: 1.0, temperature: 2.0 };
    let run = |chunk: Option<i64>, k: Kind| -> Result<Vec<Tensor>> {
        let h = h0.f_to_kind(k)?.f_detach_copy()?.set_requires_grad(true);
        let p = p0.f_to_kind(k)?.f_detach_copy()?.set_requires_grad(true);
        let (lm, teacher) = (lm.f_to_kind(k)?, teacher.f_to_kind(k)?);
        let es = h.f_linear::<Tensor>(&p, None)?;
        let t = TeacherTargets { tokens: &tokens, hidden: Some(&teacher), top_k: Some((&top_ids, &top_logits)) };
        let l = match chunk {
            Some(chunk) => distill_loss(&h, &lm, Some(&es), &t, &w, chunk, n as f64)?,
            None => distill_loss_naive(&h, &lm, Some(&es), &t, &w, n as f64)?,
        };
        l.total.f_backward()?;
        Ok(vec![l.total.detach(), l.logit, l.kl, l.embed, h.grad(), p.grad()])
    };
    let (b, f) = (run(None, kind)?, run(None, Kind::Float)?);
    let names = ["total", "ce", "kl", "embed", "dL/dh", "dL/dP"];
    chunks
        .iter()
        .map(|&c| {
            let a = run(Some(c), kind)?;
            let agree = (0..names.len()).map(|i| Ok(Agreement { name: names[i], vs_whole: rel_err(&a[i], &b[i])?, chunked_vs_f32: rel_err(&a[i], &f[i])?, whole_vs_f32: rel_err(&b[i], &f[i])? }));
            Ok((c, agree.collect::<Result<Vec<_>>>()?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn rel(a: &Tensor, b: &Tensor) -> f64 {
        let d = f64::try_from((a - b).abs().max()).unwrap();
        d / f64::try_from(b.abs().max()).unwrap().max(1e-30)
    }

    /// Chunked (chunk sizes that do and do not divide N) equals whole-logits autograd: values, the
    /// gradient at the student hidden states, and the projection's gradient.
    #[test]
    fn chunked_equals_naive_values_and_gradients() {
        tch::manual_seed(3);
        let (n, hs, ht, v, k) = (37i64, 24i64, 40i64, 301i64, 5i64);
        let opts = (Kind::Float, Device::Cpu);
        let lm_head = Tensor::randn([v, hs], opts) * 0.3;
        let proj = (Tensor::randn([ht, hs], opts) * 0.2).set_requires_grad(true);
        let tokens = Tensor::randint(v, [n], (Kind::Int64, Device::Cpu));
        let hidden_t = Tensor::randn([n, ht], opts);
        let top_ids = Tensor::randint(v, [n, k], (Kind::Int64, Device::Cpu));
        let top_logits = Tensor::randn([n, k], opts) * 3.0;
        let h0 = Tensor::randn([n, hs], opts);
        let w = DistillWeights { logit: 0.7, kl: 0.4, embed: 0.3, temperature: 2.0 };
        let run = |chunk: Option<i64>| {
            let h = h0.copy().set_requires_grad(true);
            let mut p = proj.copy().detach().set_requires_grad(true);
            let es = h.linear::<Tensor>(&p, None);
            let t = TeacherTargets { tokens: &tokens, hidden: Some(&hidden_t), top_k: Some((&top_ids, &top_logits)) };
            let l = match chunk {
                Some(c) => distill_loss(&h, &lm_head, Some(&es), &t, &w, c, 50.0).unwrap(),
                None => distill_loss_naive(&h, &lm_head, Some(&es), &t, &w, 50.0).unwrap(),
            };
            l.total.backward();
            let out = (l.total.detach(), l.logit, l.kl, l.embed, h.grad(), p.grad());
            p.zero_grad();
            out
        };
        let naive = run(None);
        assert!(f64::try_from(&naive.2).unwrap() > 0.0 && f64::try_from(&naive.3).unwrap() > 0.0);
        for chunk in [1, 8, 37, 100] {
            let c = run(Some(chunk));
            for (name, a, b) in [("total", &c.0, &naive.0), ("ce", &c.1, &naive.1), ("kl", &c.2, &naive.2), ("embed", &c.3, &naive.3), ("dL/dh", &c.4, &naive.4), ("dL/dP", &c.5, &naive.5)] {
                let e = rel(a, b);
                assert!(e < 1e-5, "chunk {chunk}: {name} differs by {e:.2e}");
            }
        }
    }

    /// The GPU acceptance's check (chunked = whole logits to 1e-3 in bf16, the real 151,674-token
    /// vocabulary), on the CPU with a small hidden size: several chunks, a ragged last one. Each bf16
    /// result is also near the f32 one (bf16 rounding), and the rule that passes either way holds.
    #[test]
    fn chunked_equals_naive_in_bf16_with_the_real_vocabulary() {
        for (chunk, agree) in chunked_vs_naive(Device::Cpu, Kind::BFloat16, 64, 96, 151_674, 300, &[64, 1024]).unwrap() {
            for a in agree {
                eprintln!("chunk {chunk}: {a:?}");
                assert!(a.vs_whole <= 1e-3, "chunk {chunk}: {} rel err {:.2e} in bf16", a.name, a.vs_whole);
                assert!(a.chunked_vs_f32 < 2e-2 && a.whole_vs_f32 < 2e-2, "chunk {chunk}: {a:?}");
                assert!(a.ok());
            }
        }
        // The rule fails a chunked result that is both unlike whole logits and further from f32.
        assert!(!Agreement { name: "x", vs_whole: 5e-3, chunked_vs_f32: 6e-3, whole_vs_f32: 3e-3 }.ok());
    }

    #[test]
    fn parts_mean_what_they_say() {
        let lm_head = Tensor::eye(4, (Kind::Float, Device::Cpu));
        let h = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0]).view([1, 4]);
        let tokens = Tensor::from_slice(&[2i64]);
        let t = TeacherTargets { tokens: &tokens, hidden: None, top_k: None };
        let l = distill_loss(&h, &lm_head, None, &t, &DistillWeights::default(), 4, 1.0).unwrap();
        assert!((f64::try_from(&l.logit).unwrap() - 4f64.ln()).abs() < 1e-6);
        let h = Tensor::from_slice(&[1.0f32, -2.0, 0.5, 3.0]).view([1, 4]);
        let ids = Tensor::from_slice(&[0i64, 1, 2, 3]).view([1, 4]);
        let t = TeacherTargets { tokens: &tokens, hidden: None, top_k: Some((&ids, &h)) };
        let w = DistillWeights { kl: 1.0, ..Default::default() };
        let l = distill_loss(&h, &lm_head, None, &t, &w, 4, 1.0).unwrap();
        assert!(f64::try_from(&l.kl).unwrap().abs() < 1e-6);
    }

    #[test]
    fn bad_shapes_are_named() {
        let t = Tensor::zeros([3], (Kind::Int64, Device::Cpu));
        let h = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
        let lm = Tensor::zeros([10, 4], (Kind::Float, Device::Cpu));
        let e = distill_loss(&h, &lm, None, &TeacherTargets { tokens: &t, hidden: None, top_k: None }, &DistillWeights::default(), 4, 1.0).err().unwrap();
        assert!(e.to_string().contains("teacher tokens"), "{e}");
    }
}
