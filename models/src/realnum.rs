//! The RealNum-Decoder (paper section 3.4 and appendix C): an InternVL backbone reads the frame's
//! tiles, the intent and the reasoning text, plus two embeddings of its own: `[STATE]`, a 1D-CNN over
//! the 16 past states, and `[ACTION]`, a trained query placed last. The backbone's output at
//! `[ACTION]` is the initial state of a GRU that predicts each of the 20 waypoints as an offset from
//! the one before it, fed its own previous waypoint (autoregressive, no teacher forcing).
//!
//! On disk a decoder is a backbone folder (InternVL `config.json` + safetensors, any layout) with a
//! `realnum/` folder beside the weights: `realnum/config.json` ([`RealNumConfig`]) and
//! `realnum/model.safetensors` (`state_encoder.*`, `action_query`, `waypoint_head.*`), loaded by name
//! like every other checkpoint. The names follow PyTorch's `nn.Conv1d`, `nn.Linear` and `nn.GRUCell`,
//! so `scripts/reference/realnum_fixture.py` builds the same head from the same file.

use std::path::Path;

use ogd_checkpoints::safetensors::Checkpoint;
use ogd_checkpoints::weights::{Init, Source, Weights};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::internvl::InternVl;
use crate::nn::Linear;
use crate::{ModelError, Result};

/// Past states per frame (t = -3.75 .. 0 s at 4 Hz) and their features (x, y, vx, vy, ax, ay).
pub const PAST_STEPS: i64 = 16;
pub const STATE_FEATURES: i64 = 6;
/// Waypoints predicted (t = 0.25 .. 5 s).
pub const HORIZON: i64 = 20;

/// `realnum/config.json`: the sizes of the parts the backbone does not have.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RealNumConfig {
    /// Output channels of each Conv1d over the past states (same padding, ReLU after each).
    pub state_channels: Vec<i64>,
    pub kernel_size: i64,
    pub gru_hidden: i64,
    /// Past-state features are divided by these (x, y, vx, vy, ax, ay) before the CNN, so its inputs
    /// are of order one.
    pub state_scale: [f64; 6],
    /// Metres per GRU unit: waypoints are fed back divided by it, offsets come out multiplied by it.
    pub position_scale: f64,
}

impl Default for RealNumConfig {
    fn default() -> Self {
        RealNumConfig { state_channels: vec![64, 128], kernel_size: 3, gru_hidden: 256, state_scale: [10.0, 10.0, 10.0, 10.0, 5.0, 5.0], position_scale: 5.0 }
    }
}

impl RealNumConfig {
    pub fn from_file(path: &Path) -> Result<RealNumConfig> {
        let bad = |message: String| ModelError::Config { path: path.into(), message };
        let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        let cfg: RealNumConfig = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        cfg.validate().map_err(bad)?;
        Ok(cfg)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.state_channels.is_empty() || self.state_channels.iter().any(|&c| c < 1) {
            return Err(format!("state_channels {:?}: expected one or more positive channel counts", self.state_channels));
        }
        if self.kernel_size < 1 || self.kernel_size % 2 == 0 {
            return Err(format!("kernel_size {}: expected an odd size (same padding keeps the 16 steps)", self.kernel_size));
        }
        if self.gru_hidden < 1 {
            return Err(format!("gru_hidden {}: expected a positive size", self.gru_hidden));
        }
        if self.state_scale.iter().chain([&self.position_scale]).any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("state_scale and position_scale must be positive".into());
        }
        Ok(())
    }
}

/// `[STATE]`: Conv1d + ReLU layers over the 16 past states, flattened and projected to the backbone's
/// hidden size.
pub struct StateEncoder {
    /// (weight [out, in, k], bias [out]) per layer.
    convs: Vec<(Tensor, Tensor)>,
    proj: Linear,
    scale: Tensor,
    padding: i64,
}

impl StateEncoder {
    pub fn new(w: &Weights, cfg: &RealNumConfig, hidden: i64) -> Result<StateEncoder> {
        let mut c_in = STATE_FEATURES;
        let mut convs = Vec::with_capacity(cfg.state_channels.len());
        for (i, &c) in cfg.state_channels.iter().enumerate() {
            let l = w.pp("convs").pp(i);
            convs.push((l.get("weight", &[c, c_in, cfg.kernel_size], Init::Normal)?, l.get("bias", &[c], Init::Zeros)?));
            c_in = c;
        }
        let proj = Linear::new(&w.pp("proj"), c_in * PAST_STEPS, hidden, true)?;
        let scale = Tensor::f_from_slice(&cfg.state_scale)?.f_to_kind(w.kind)?.f_to_device(w.device)?;
        Ok(StateEncoder { convs, proj, scale, padding: cfg.kernel_size / 2 })
    }

    /// [B, H] of past states [B, 16, 6].
    pub fn forward(&self, past: &Tensor) -> Result<Tensor> {
        let b = past.size()[0];
        let mut x = (past.f_to_kind(self.scale.kind())? / &self.scale).f_transpose(1, 2)?; // [B, 6, 16]
        for (weight, bias) in &self.convs {
            x = x.f_conv1d(weight, Some(bias), [1], [self.padding], [1], 1)?.f_relu()?;
        }
        self.proj.forward(&x.f_reshape([b, -1])?)
    }
}

/// The GRU that turns the `[ACTION]` output into waypoints: h0 = tanh(init(a)); per step
/// h = GRUCell(w_prev / scale, h), w = w_prev + scale * out(h), from w_0 = (0, 0), the ego origin.
pub struct WaypointGru {
    init: Linear,
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    out: Linear,
    position_scale: f64,
}

impl WaypointGru {
    pub fn new(w: &Weights, cfg: &RealNumConfig, hidden: i64) -> Result<WaypointGru> {
        let g = cfg.gru_hidden;
        let gru = w.pp("gru");
        Ok(WaypointGru {
            init: Linear::new(&w.pp("init"), hidden, g, true)?,
            weight_ih: gru.get("weight_ih", &[3 * g, 2], Init::Normal)?,
            weight_hh: gru.get("weight_hh", &[3 * g, g], Init::Normal)?,
            bias_ih: gru.get("bias_ih", &[3 * g], Init::Zeros)?,
            bias_hh: gru.get("bias_hh", &[3 * g], Init::Zeros)?,
            out: Linear::new(&w.pp("out"), g, 2, true)?,
            position_scale: cfg.position_scale,
        })
    }

    /// Waypoints [B, 20, 2] (metres, ego frame) from the `[ACTION]` output [B, H]; computed in f32
    /// whatever the backbone's dtype (20 small sequential steps; precision matters more than speed).
    pub fn forward(&self, action: &Tensor) -> Result<Tensor> {
        let f32 = |t: &Tensor| t.f_to_kind(Kind::Float);
        let (wih, whh, bih, bhh) = (f32(&self.weight_ih)?, f32(&self.weight_hh)?, f32(&self.bias_ih)?, f32(&self.bias_hh)?);
        let init = Linear { weight: f32(&self.init.weight)?, key: String::new(), bias: self.init.bias.as_ref().map(f32).transpose()?, lora: None, fp8_scale: None };
        let out = Linear { weight: f32(&self.out.weight)?, key: String::new(), bias: self.out.bias.as_ref().map(f32).transpose()?, lora: None, fp8_scale: None };
        let mut h = init.forward(&f32(action)?)?.f_tanh()?;
        let mut prev = Tensor::f_zeros([action.size()[0], 2], (Kind::Float, action.device()))?;
        let mut points = Vec::with_capacity(HORIZON as usize);
        for _ in 0..HORIZON {
            h = (&prev / self.position_scale).f_gru_cell(&h, &wih, &whh, Some(&bih), Some(&bhh))?;
            prev = &prev + out.forward(&h)? * self.position_scale;
            points.push(prev.shallow_clone());
        }
        Ok(Tensor::f_stack(&points, 1)?)
    }
}

pub struct RealNumDecoder {
    pub cfg: RealNumConfig,
    pub backbone: InternVl,
    pub state_encoder: StateEncoder,
    /// The `[ACTION]` query embedding [H].
    pub action_query: Tensor,
    pub waypoint_head: WaypointGru,
}

impl RealNumDecoder {
    /// A decoder folder: the backbone's files and `realnum/` (module docs). Also returns the
    /// backbone's checkpoint, which [`RealNumDecoder::save`] copies the untrained tensors from.
    pub fn load(dir: &Path, kind: Kind, device: Device) -> Result<(RealNumDecoder, std::sync::Arc<Checkpoint>)> {
        let (backbone, ckpt) = InternVl::load(dir, kind, device)?;
        let head = dir.join("realnum");
        let cfg = RealNumConfig::from_file(&head.join("config.json"))?;
        let w = Weights::new(Source::Checkpoint(std::sync::Arc::new(Checkpoint::open(&head)?)), kind, device);
        Ok((Self::new(backbone, cfg, &w)?, ckpt))
    }

    /// The backbone LLM's decoder layers and final norm (what `train_llm` trains), by their names
    /// in the original module tree (`language_model.model.layers.{i}...`).
    pub fn llm_parameters(&self) -> Vec<(String, Tensor)> {
        let lm = &self.backbone.language_model;
        let mut v: Vec<(String, Tensor)> = Vec::new();
        for (i, layer) in lm.layers.iter().enumerate() {
            v.extend(layer.weights().into_iter().map(|(n, t)| (format!("language_model.model.layers.{i}.{n}"), t)));
        }
        v.push(("language_model.model.norm.weight".into(), lm.norm.weight.shallow_clone()));
        v
    }

    /// Write a complete decoder folder to `dir`: the backbone's tensors under the names of the
    /// layout it was loaded from (`trained` ones, by module-tree name, replace the loaded values),
    /// its config.json, and `realnum/`. `source_dir` / `source` are where it was loaded from.
    pub fn save(&self, dir: &Path, source_dir: &Path, source: &Checkpoint, trained: &[(String, Tensor)]) -> Result<()> {
        let io = |p: &Path, e: std::io::Error| ModelError::Config { path: p.into(), message: format!("cannot write: {e}") };
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let rename = self.backbone.layout.renamer();
        let by_key: std::collections::HashMap<String, &Tensor> = trained.iter().map(|(n, t)| (rename(n), t)).collect();
        let mut tensors: Vec<(String, Tensor)> = Vec::new();
        for name in source.names() {
            // Stored in the dtype the source has (a bf16 checkpoint stays bf16).
            let kind = source.kind(name).unwrap_or(Kind::Float);
            let t = match by_key.get(name) {
                Some(t) => t.f_detach()?.f_to_kind(kind)?.f_to_device(Device::Cpu)?,
                None => source.load(name, kind, Device::Cpu)?,
            };
            tensors.push((name.to_string(), t));
        }
        let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        ogd_checkpoints::safetensors::save(&dir.join("model.safetensors"), &refs, None)?;
        std::fs::copy(source_dir.join("config.json"), dir.join("config.json")).map_err(|e| io(&dir.join("config.json"), e))?;
        save_head(dir, &self.cfg, &self.head_parameters())
    }

    /// The decoder over `backbone`, its own parts from `w` (at the root of `realnum/model.safetensors`).
    pub fn new(backbone: InternVl, cfg: RealNumConfig, w: &Weights) -> Result<RealNumDecoder> {
        cfg.validate().map_err(|message| ModelError::Config { path: "realnum/config.json".into(), message })?;
        let h = backbone.cfg.llm.hidden_size;
        Ok(RealNumDecoder {
            state_encoder: StateEncoder::new(&w.pp("state_encoder"), &cfg, h)?,
            action_query: w.get("action_query", &[h], Init::Normal)?,
            waypoint_head: WaypointGru::new(&w.pp("waypoint_head"), &cfg, h)?,
            cfg,
            backbone,
        })
    }

    /// The backbone's input [B, S + 2, H]: the prompt's embeddings (tiles written over its
    /// `<IMG_CONTEXT>` tokens), then `[STATE]`, then `[ACTION]`. The prompts of one call have one
    /// length (the trainer passes one sample at a time).
    pub fn sequence(&self, input_ids: &Tensor, pixel_values: Option<&Tensor>, past: &Tensor) -> Result<Tensor> {
        self.sequence_of(self.backbone.embed(input_ids, pixel_values)?, past)
    }

    /// [`Self::sequence`] after the prompt's embeddings [B, S, H].
    fn sequence_of(&self, prompt: Tensor, past: &Tensor) -> Result<Tensor> {
        let (b, h) = (prompt.size()[0], prompt.size()[2]);
        if past.size() != [b, PAST_STEPS, STATE_FEATURES] {
            return Err(ModelError::Input(format!("past states of shape {:?}, expected [{b}, {PAST_STEPS}, {STATE_FEATURES}]", past.size())));
        }
        let state = self.state_encoder.forward(past)?.f_to_kind(prompt.kind())?.f_unsqueeze(1)?;
        // In the prompt's dtype: cat would otherwise promote the whole sequence to the query's.
        let action = self.action_query.f_to_kind(prompt.kind())?.f_view([1, 1, h])?.f_expand([b, 1, h], false)?;
        Ok(Tensor::f_cat(&[prompt, state, action], 1)?)
    }

    /// Waypoints [B, 20, 2] from the backbone's last layer output [B, S + 2, H] (before the final
    /// norm, as the layer loop returns it).
    pub fn waypoints(&self, layer_out: &Tensor) -> Result<Tensor> {
        let s = layer_out.size()[1];
        let action = self.backbone.language_model.norm.forward(&layer_out.f_select(1, s - 1)?)?;
        self.waypoint_head.forward(&action)
    }

    /// [`Self::waypoints`] of a right-padded batch: sample b's [ACTION] output at row `last[b]` [B].
    pub fn waypoints_at(&self, layer_out: &Tensor, last: &Tensor) -> Result<Tensor> {
        let b = layer_out.size()[0];
        if last.size() != [b] {
            return Err(ModelError::Input(format!("{:?} [ACTION] rows for a batch of {b}", last.size())));
        }
        let rows = Tensor::f_arange(b, (tch::Kind::Int64, layer_out.device()))?;
        let action = layer_out.f_index(&[Some(rows), Some(last.shallow_clone())])?;
        self.waypoint_head.forward(&self.backbone.language_model.norm.forward(&action)?)
    }

    /// The whole decoder as one graph: waypoints [B, 20, 2].
    pub fn forward(&self, input_ids: &Tensor, pixel_values: Option<&Tensor>, past: &Tensor) -> Result<Tensor> {
        self.waypoints(&self.backbone.language_model.body(&self.sequence(input_ids, pixel_values, past)?)?)
    }

    /// [`Self::forward`] with the image tokens at `positions` ([`InternVl::embed_at`]): nothing read
    /// back to the host, so a batch-1 prediction can be captured as a CUDA graph and replayed.
    pub fn forward_at(&self, input_ids: &Tensor, pixel_values: &Tensor, positions: &Tensor, past: &Tensor) -> Result<Tensor> {
        let prompt = self.backbone.embed_at(input_ids, pixel_values, positions)?;
        self.waypoints(&self.backbone.language_model.body(&self.sequence_of(prompt, past)?)?)
    }

    /// The decoder's own parameters (name, handle), for the optimizer and for saving.
    pub fn head_parameters(&self) -> Vec<(String, Tensor)> {
        let mut v = Vec::new();
        for (i, (w, b)) in self.state_encoder.convs.iter().enumerate() {
            v.push((format!("state_encoder.convs.{i}.weight"), w.shallow_clone()));
            v.push((format!("state_encoder.convs.{i}.bias"), b.shallow_clone()));
        }
        let lin = |v: &mut Vec<(String, Tensor)>, name: &str, l: &Linear| {
            v.push((format!("{name}.weight"), l.weight.shallow_clone()));
            if let Some(b) = &l.bias {
                v.push((format!("{name}.bias"), b.shallow_clone()));
            }
        };
        lin(&mut v, "state_encoder.proj", &self.state_encoder.proj);
        v.push(("action_query".into(), self.action_query.shallow_clone()));
        let g = &self.waypoint_head;
        lin(&mut v, "waypoint_head.init", &g.init);
        for (n, t) in [("weight_ih", &g.weight_ih), ("weight_hh", &g.weight_hh), ("bias_ih", &g.bias_ih), ("bias_hh", &g.bias_hh)] {
            v.push((format!("waypoint_head.gru.{n}"), t.shallow_clone()));
        }
        lin(&mut v, "waypoint_head.out", &g.out);
        v
    }
}

/// A freshly initialised head for a backbone of hidden size `hidden`, as PyTorch initialises these
/// modules (weights and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)); the GRU's fan-in is its hidden
/// size; the query N(0, 0.02)), except the output layer, which starts at zero so an untrained decoder
/// predicts standing still. Seeded: the same seed gives the same head.
pub fn fresh_head(cfg: &RealNumConfig, hidden: i64, seed: i64) -> Result<Vec<(String, Tensor)>> {
    cfg.validate().map_err(|message| ModelError::Config { path: "realnum/config.json".into(), message })?;
    // Every tensor keyed by (seed, name): no global generator, independent of the order.
    let key = ogd_ops::rng::Key::new(seed as u64);
    let mut v: Vec<(String, Tensor)> = Vec::new();
    let mut uniform = |name: String, shape: &[i64], fan_in: i64| -> Result<()> {
        let bound = 1.0 / (fan_in as f64).sqrt();
        let t = ogd_ops::rng::uniform_range(key.fold_str(&name), shape, -bound, bound, Kind::Float, Device::Cpu)?;
        v.push((name, t));
        Ok(())
    };
    let mut c_in = STATE_FEATURES;
    for (i, &c) in cfg.state_channels.iter().enumerate() {
        let fan = c_in * cfg.kernel_size;
        uniform(format!("state_encoder.convs.{i}.weight"), &[c, c_in, cfg.kernel_size], fan)?;
        uniform(format!("state_encoder.convs.{i}.bias"), &[c], fan)?;
        c_in = c;
    }
    let flat = c_in * PAST_STEPS;
    uniform("state_encoder.proj.weight".into(), &[hidden, flat], flat)?;
    uniform("state_encoder.proj.bias".into(), &[hidden], flat)?;
    let g = cfg.gru_hidden;
    uniform("waypoint_head.init.weight".into(), &[g, hidden], hidden)?;
    uniform("waypoint_head.init.bias".into(), &[g], hidden)?;
    for (n, shape) in [("weight_ih", vec![3 * g, 2]), ("weight_hh", vec![3 * g, g]), ("bias_ih", vec![3 * g]), ("bias_hh", vec![3 * g])] {
        uniform(format!("waypoint_head.gru.{n}"), &shape, g)?;
    }
    v.push(("action_query".into(), ogd_ops::rng::normal(key.fold_str("action_query"), &[hidden], Kind::Float, Device::Cpu)? * 0.02));
    v.push(("waypoint_head.out.weight".into(), Tensor::f_zeros([2, g], (Kind::Float, Device::Cpu))?));
    v.push(("waypoint_head.out.bias".into(), Tensor::f_zeros([2], (Kind::Float, Device::Cpu))?));
    Ok(v)
}

/// Write `realnum/` (config and head) into the decoder folder `dir`.
pub fn save_head(dir: &Path, cfg: &RealNumConfig, head: &[(String, Tensor)]) -> Result<()> {
    let out = dir.join("realnum");
    std::fs::create_dir_all(&out).map_err(|e| ModelError::Config { path: out.clone(), message: format!("cannot create: {e}") })?;
    let text = serde_json::to_string_pretty(cfg).expect("config serialises");
    std::fs::write(out.join("config.json"), text).map_err(|e| ModelError::Config { path: out.join("config.json"), message: format!("cannot write: {e}") })?;
    let cpu: Vec<(String, Tensor)> = head.iter().map(|(n, t)| Ok((n.clone(), t.f_detach()?.f_to_kind(Kind::Float)?.f_to_device(Device::Cpu)?.f_contiguous()?))).collect::<Result<_>>()?;
    let refs: Vec<(&str, &Tensor)> = cpu.iter().map(|(n, t)| (n.as_str(), t)).collect();
    ogd_checkpoints::safetensors::save(&out.join("model.safetensors"), &refs, None)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{fixture, rel_err};

    /// A decoder folder in a temporary directory: the backbone's files and `realnum/` from `head`.
    fn decoder_folder(tag: &str, backbone: &Path, head: &Path) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("ogd-realnum-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("realnum")).unwrap();
        for f in ["config.json", "model.safetensors"] {
            std::fs::copy(backbone.join(f), dir.join(f)).unwrap();
            std::fs::copy(head.join(f), dir.join("realnum").join(f)).unwrap();
        }
        dir
    }

    /// The decoder against scripts/reference/realnum_fixture.py: transformers' InternVL over the tiny
    /// backbone with PyTorch's Conv1d / Linear / GRUCell head, outputs and gradients.
    #[test]
    fn matches_the_pytorch_reference() {
        let (hub, fx) = (fixture("internvl-300m-hub"), fixture("realnum-tiny"));
        let dir = decoder_folder("reference", &hub, &fx.join("realnum"));
        let (m, _) = RealNumDecoder::load(&dir, Kind::Float, Device::Cpu).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        let (prompt, r) = (Checkpoint::open(&hub.join("reference.safetensors")).unwrap(), Checkpoint::open(&fx.join("reference.safetensors")).unwrap());
        let get = |n: &str| r.load(n, Kind::Float, Device::Cpu).unwrap();
        let ids = prompt.load("input_ids", Kind::Int64, Device::Cpu).unwrap();
        let (px, past) = (prompt.load("pixel_values", Kind::Float, Device::Cpu).unwrap(), get("past"));
        let state = m.state_encoder.forward(&past).unwrap();
        assert!(rel_err(&state, &get("state_embedding")) < 1e-5, "state embedding {}", rel_err(&state, &get("state_embedding")));
        let head = m.head_parameters();
        for (_, t) in &head {
            let _ = t.shallow_clone().set_requires_grad(true);
        }
        let wp = m.forward(&ids, Some(&px), &past).unwrap();
        assert_eq!(wp.size(), [1, HORIZON, 2]);
        let e = rel_err(&wp, &get("waypoints"));
        assert!(e < 1e-4, "waypoints {e}");
        // With the image tokens at given positions (what a graphed prediction runs): the same waypoints.
        let positions = ids.get(0).eq(m.backbone.cfg.image_token_id).nonzero().squeeze_dim(1);
        assert!(positions.size()[0] > 0);
        let at = tch::no_grad(|| m.forward_at(&ids, &px, &positions, &past)).unwrap();
        assert!(at.equal(&wp.detach()), "forward_at differs from forward by {}", rel_err(&at, &wp));
        (&wp * get("loss_weights")).sum(Kind::Float).backward();
        for name in ["state_encoder.convs.0.weight", "action_query", "waypoint_head.gru.weight_hh", "waypoint_head.out.bias"] {
            let g = head.iter().find(|(n, _)| n == name).unwrap().1.grad();
            let e = rel_err(&g, &get(&format!("grad.{name}")));
            assert!(e < 1e-4, "gradient of {name}: {e}");
        }
    }

    #[test]
    fn a_fresh_head_loads_and_stands_still() {
        let cfg = RealNumConfig { state_channels: vec![8], gru_hidden: 16, ..Default::default() };
        let head = fresh_head(&cfg, 64, 3).unwrap();
        let dir = std::env::temp_dir().join(format!("ogd-realnum-{}", std::process::id()));
        save_head(&dir, &cfg, &head).unwrap();
        let w = Weights::new(Source::Checkpoint(std::sync::Arc::new(Checkpoint::open(&dir.join("realnum")).unwrap())), Kind::Float, Device::Cpu);
        assert_eq!(RealNumConfig::from_file(&dir.join("realnum/config.json")).unwrap(), cfg);
        let gru = WaypointGru::new(&w.pp("waypoint_head"), &cfg, 64).unwrap();
        let wp = gru.forward(&Tensor::randn([3, 64], (Kind::Float, Device::Cpu))).unwrap();
        assert_eq!(wp.size(), [3, HORIZON, 2]);
        assert_eq!(f64::try_from(wp.abs().max()).unwrap(), 0.0);
        let enc = StateEncoder::new(&w.pp("state_encoder"), &cfg, 64).unwrap();
        assert_eq!(enc.forward(&Tensor::randn([3, 16, 6], (Kind::Float, Device::Cpu))).unwrap().size(), [3, 64]);
        let bad = RealNumConfig { kernel_size: 2, ..cfg };
        assert!(bad.validate().unwrap_err().contains("kernel_size 2"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
