#!/usr/bin/env python3
"""The RealNum-Decoder reference: transformers' InternVL over the tiny backbone of tiny_models.py, with
the decoder's own parts built from PyTorch modules (nn.Conv1d + ReLU, nn.Linear, nn.GRUCell), for
models/src/realnum.rs's fidelity test.

Writes tests/fixtures/models/realnum-tiny/: realnum/config.json and realnum/model.safetensors (the head,
under the names ogd loads; the backbone is internvl-300m-hub, whose reference.safetensors holds the
prompt ids and tiles used here), and reference.safetensors with the past states, the [STATE] embedding,
the 20 waypoints and the gradients of sum(waypoints * loss_weights) with respect to some head parameters.

    python3 scripts/reference/tiny_models.py   # first, for the backbone
    python3 scripts/reference/realnum_fixture.py
"""
import json
import pathlib

import torch
from safetensors.torch import load_file, save_file
from torch import nn

ROOT = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "models"
CFG = {"state_channels": [16, 32], "kernel_size": 3, "gru_hidden": 48,
       "state_scale": [10.0, 10.0, 10.0, 10.0, 5.0, 5.0], "position_scale": 5.0}


class Head(nn.Module):
    def __init__(self, hidden):
        super().__init__()
        self.state_encoder = nn.Module()
        chans, c_in = [], 6
        for c in CFG["state_channels"]:
            chans.append(nn.Conv1d(c_in, c, CFG["kernel_size"], padding=CFG["kernel_size"] // 2))
            c_in = c
        self.state_encoder.convs = nn.ModuleList(chans)
        self.state_encoder.proj = nn.Linear(c_in * 16, hidden)
        self.action_query = nn.Parameter(torch.randn(hidden) * 0.5)
        self.waypoint_head = nn.Module()
        g = CFG["gru_hidden"]
        self.waypoint_head.init = nn.Linear(hidden, g)
        self.waypoint_head.gru = nn.GRUCell(2, g)
        self.waypoint_head.out = nn.Linear(g, 2)

    def state(self, past):
        x = (past / torch.tensor(CFG["state_scale"])).transpose(1, 2)
        for conv in self.state_encoder.convs:
            x = torch.relu(conv(x))
        return self.state_encoder.proj(x.reshape(x.shape[0], -1))

    def waypoints(self, action):
        s = CFG["position_scale"]
        h = torch.tanh(self.waypoint_head.init(action))
        prev = torch.zeros(action.shape[0], 2)
        out = []
        for _ in range(20):
            h = self.waypoint_head.gru(prev / s, h)
            prev = prev + self.waypoint_head.out(h) * s
            out.append(prev)
        return torch.stack(out, 1)


def main():
    from transformers import InternVLForConditionalGeneration
    torch.manual_seed(5)
    hub = ROOT / "internvl-300m-hub"
    model = InternVLForConditionalGeneration.from_pretrained(hub, attn_implementation="eager", dtype=torch.float32).eval()
    ref = load_file(str(hub / "reference.safetensors"))
    input_ids, pixel_values = ref["input_ids"], ref["pixel_values"].float()
    hidden = model.config.text_config.hidden_size
    head = Head(hidden)
    with torch.no_grad():  # the output layer too (ogd's fresh head zeroes it; a test must see it work)
        for p in head.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    # A plausible state history: moving forward at about 8 m/s, turning slightly.
    t = torch.arange(-15, 1).float() * 0.25
    past = torch.stack([8 * t, 0.3 * t ** 2, torch.full_like(t, 8.0), 0.6 * t, torch.full_like(t, 0.2), torch.full_like(t, 0.6)], -1)
    past = (past + torch.randn(16, 6) * 0.05).unsqueeze(0)

    m = model.model
    embeds = m.get_input_embeddings()(input_ids)
    image = m.get_image_features(pixel_values=pixel_values, vision_feature_layer=-1, vision_feature_select_strategy="default",
                                 return_dict=True).pooler_output
    mask = (input_ids == model.config.image_token_id).unsqueeze(-1)
    embeds = embeds.masked_scatter(mask, image.to(embeds.dtype))
    state = head.state(past)
    seq = torch.cat([embeds, state.unsqueeze(1), head.action_query.view(1, 1, -1)], 1)
    last = m.language_model(inputs_embeds=seq).last_hidden_state  # after the final norm
    waypoints = head.waypoints(last[:, -1])
    loss_weights = torch.randn(waypoints.shape)
    (waypoints * loss_weights).sum().backward()

    out = ROOT / "realnum-tiny"
    (out / "realnum").mkdir(parents=True, exist_ok=True)
    (out / "realnum" / "config.json").write_text(json.dumps(CFG, indent=1))
    save_file({k: v.detach().contiguous() for k, v in head.state_dict().items()}, str(out / "realnum" / "model.safetensors"))
    grads = {f"grad.{n}": p.grad.contiguous() for n, p in head.named_parameters()
             if n in ["state_encoder.convs.0.weight", "action_query", "waypoint_head.gru.weight_hh", "waypoint_head.out.bias"]}
    save_file({"past": past.contiguous(),
               "state_embedding": state.detach().contiguous(), "waypoints": waypoints.detach().contiguous(),
               "loss_weights": loss_weights.contiguous(), **grads}, str(out / "reference.safetensors"))
    print("realnum-tiny:", sum(p.numel() for p in head.parameters()), "head parameters; waypoint 20:", waypoints[0, -1].tolist())


if __name__ == "__main__":
    main()
