"""Depth Anything V2 in plain PyTorch, module for module as the original code lays it out
(depth_anything_v2/dinov2.py, dinov2_layers/*, dpt.py, util/blocks.py), so that its state dict
has the original key names. Used by make_model_fixtures.py and convert_pth.py; never by odgpu.

Numerics follow the original: exact GELU, LayerNorm eps 1e-6, bicubic position-embedding resize
with scale_factor (n + 0.1) / 37, bilinear align_corners=True in the fusion blocks and the head.
"""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class Attention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * (c // self.heads) ** -0.5, qkv[1], qkv[2]
        a = (q @ k.transpose(-2, -1)).softmax(dim=-1)
        return self.proj((a @ v).transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, dim, heads, hidden):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, hidden)
        self.ls2 = LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, dim, patch):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoVisionTransformer(nn.Module):
    def __init__(self, dim, depth, heads, hidden, patch=14, grid=37, interpolate_offset=0.1):
        super().__init__()
        self.patch = patch
        self.interpolate_offset = interpolate_offset
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.patch_embed = PatchEmbed(dim, patch)
        self.blocks = nn.ModuleList([Block(dim, heads, hidden) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, x, w, h):
        npatch = x.shape[1] - 1
        n = self.pos_embed.shape[1] - 1
        if npatch == n and w == h:
            return self.pos_embed
        cls, patch_pos = self.pos_embed[:, 0], self.pos_embed[:, 1:]
        dim = x.shape[-1]
        w0, h0 = w // self.patch, h // self.patch
        sqrt_n = math.sqrt(n)
        if self.interpolate_offset:
            w0, h0 = w0 + self.interpolate_offset, h0 + self.interpolate_offset
            kw = {"scale_factor": (float(w0) / sqrt_n, float(h0) / sqrt_n)}
        else:  # what current transformers does
            kw = {"size": (int(w0), int(h0))}
        patch_pos = F.interpolate(
            patch_pos.reshape(1, int(sqrt_n), int(sqrt_n), dim).permute(0, 3, 1, 2), mode="bicubic", antialias=False, **kw
        )
        assert int(w0) == patch_pos.shape[-2] and int(h0) == patch_pos.shape[-1]
        patch_pos = patch_pos.permute(0, 2, 3, 1).view(1, -1, dim)
        return torch.cat((cls.unsqueeze(0), patch_pos), dim=1)

    def get_intermediate_layers(self, x, taps):
        b, _, w, h = x.shape
        x = self.patch_embed(x)
        x = torch.cat((self.cls_token.expand(b, -1, -1), x), dim=1)
        x = x + self.interpolate_pos_encoding(x, w, h)
        out = []
        for i, blk in enumerate(self.blocks):
            x = blk(x)
            if i in taps:
                out.append(self.norm(x)[:, 1:])
        return out


class ResidualConvUnit(nn.Module):
    def __init__(self, f):
        super().__init__()
        self.conv1 = nn.Conv2d(f, f, 3, 1, 1)
        self.conv2 = nn.Conv2d(f, f, 3, 1, 1)
        self.activation = nn.ReLU(False)

    def forward(self, x):
        return self.conv2(self.activation(self.conv1(self.activation(x)))) + x


class FeatureFusionBlock(nn.Module):
    def __init__(self, f):
        super().__init__()
        self.out_conv = nn.Conv2d(f, f, 1, 1, 0)
        self.resConfUnit1 = ResidualConvUnit(f)
        self.resConfUnit2 = ResidualConvUnit(f)

    def forward(self, *xs, size=None):
        out = xs[0]
        if len(xs) == 2:
            out = out + self.resConfUnit1(xs[1])
        out = self.resConfUnit2(out)
        mod = {"scale_factor": 2} if size is None else {"size": size}
        out = F.interpolate(out, **mod, mode="bilinear", align_corners=True)
        return self.out_conv(out)


class Scratch(nn.Module):
    pass


class DPTHead(nn.Module):
    def __init__(self, dim, features, out_channels, head_hidden=32, metric=True):
        super().__init__()
        oc = out_channels
        self.projects = nn.ModuleList([nn.Conv2d(dim, c, 1, 1, 0) for c in oc])
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(oc[0], oc[0], 4, 4, 0),
                nn.ConvTranspose2d(oc[1], oc[1], 2, 2, 0),
                nn.Identity(),
                nn.Conv2d(oc[3], oc[3], 3, 2, 1),
            ]
        )
        s = Scratch()
        for i, c in enumerate(oc):
            setattr(s, f"layer{i + 1}_rn", nn.Conv2d(c, features, 3, 1, 1, bias=False))
        for k in range(1, 5):
            setattr(s, f"refinenet{k}", FeatureFusionBlock(features))
        s.output_conv1 = nn.Conv2d(features, features // 2, 3, 1, 1)
        s.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, head_hidden, 3, 1, 1),
            nn.ReLU(True),
            nn.Conv2d(head_hidden, 1, 1, 1, 0),
            nn.Sigmoid() if metric else nn.ReLU(True),
        )
        self.scratch = s

    def forward(self, feats, ph, pw, patch=14, trace=None):
        out = []
        for i, x in enumerate(feats):
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[-1], ph, pw)
            out.append(self.resize_layers[i](self.projects[i](x)))
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(out[0]), s.layer2_rn(out[1]), s.layer3_rn(out[2]), s.layer4_rn(out[3])
        p4 = s.refinenet4(l4, size=l3.shape[2:])
        p3 = s.refinenet3(p4, l3, size=l2.shape[2:])
        p2 = s.refinenet2(p3, l2, size=l1.shape[2:])
        p1 = s.refinenet1(p2, l1)
        if trace is not None:
            trace.extend([p4, p3, p2, p1])
        o = s.output_conv1(p1)
        o = F.interpolate(o, (int(ph * patch), int(pw * patch)), mode="bilinear", align_corners=True)
        return s.output_conv2(o)


class DepthAnythingV2(nn.Module):
    def __init__(self, cfg, interpolate_offset=0.1):
        super().__init__()
        e, h = cfg["encoder"], cfg["head"]
        self.taps = e["taps"]
        self.patch = e["patch"]
        self.metric = cfg["output"]["type"] == "metric"
        self.max_depth = cfg["output"].get("max_depth", 1.0)
        self.pretrained = DinoVisionTransformer(
            e["embed_dim"], e["depth"], e["heads"], e["mlp_hidden"], e["patch"], e["pos_grid"], interpolate_offset
        )
        self.depth_head = DPTHead(e["embed_dim"], h["features"], h["out_channels"], h["head_hidden"], self.metric)

    def forward(self, x, trace=None):
        ph, pw = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        feats = self.pretrained.get_intermediate_layers(x, self.taps)
        if trace is not None:
            trace.extend(feats)
        d = self.depth_head(feats, ph, pw, self.patch, trace)
        return (d * self.max_depth if self.metric else d).squeeze(1)


def lower_bound_size(h, w, size=518, multiple=14):
    """The original Resize(keep_aspect_ratio=True, resize_method='lower_bound')."""
    import numpy as np

    scale = max(size / h, size / w)

    def side(x):
        y = int(np.round(x / multiple) * multiple)
        if y < size:
            y = int(np.ceil(x / multiple) * multiple)
        return y

    return side(scale * h), side(scale * w)


def image2tensor(rgb_uint8, size=518):
    """The original infer_image preprocessing on an RGB uint8 array (cv2 bicubic on floats)."""
    import cv2
    import numpy as np

    img = rgb_uint8.astype(np.float64) / 255.0
    h, w = lower_bound_size(img.shape[0], img.shape[1], size)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    img = (img - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float()[None]


def hf_state_dict(sd):
    """Original names -> HuggingFace DepthAnythingForDepthEstimation names (qkv split by rows)."""
    out = {}
    for k, v in sd.items():
        if k.startswith("pretrained."):
            r = k[len("pretrained.") :]
            if r in ("cls_token", "mask_token"):
                out[f"backbone.embeddings.{r}"] = v
            elif r == "pos_embed":
                out["backbone.embeddings.position_embeddings"] = v
            elif r.startswith("patch_embed.proj."):
                out["backbone.embeddings.patch_embeddings.projection." + r.split(".")[-1]] = v
            elif r.startswith("norm."):
                out["backbone.layernorm." + r.split(".")[-1]] = v
            else:
                _, i, sub = r.split(".", 2)
                l = f"backbone.encoder.layer.{i}"
                if sub == "ls1.gamma":
                    out[f"{l}.layer_scale1.lambda1"] = v
                elif sub == "ls2.gamma":
                    out[f"{l}.layer_scale2.lambda1"] = v
                elif sub.startswith("attn.qkv."):
                    wb = sub.split(".")[-1]
                    for name, part in zip(("query", "key", "value"), v.chunk(3, dim=0)):
                        out[f"{l}.attention.attention.{name}.{wb}"] = part.contiguous()
                elif sub.startswith("attn.proj."):
                    out[f"{l}.attention.output.dense." + sub.split(".")[-1]] = v
                else:
                    out[f"{l}.{sub}"] = v
            continue
        r = k[len("depth_head.") :]
        parts = r.split(".")
        if parts[0] == "projects":
            out[f"neck.reassemble_stage.layers.{parts[1]}.projection.{parts[2]}"] = v
        elif parts[0] == "resize_layers":
            out[f"neck.reassemble_stage.layers.{parts[1]}.resize.{parts[2]}"] = v
        elif parts[1].endswith("_rn"):
            out[f"neck.convs.{int(parts[1][5]) - 1}.{parts[2]}"] = v
        elif parts[1].startswith("refinenet"):
            l = f"neck.fusion_stage.layers.{4 - int(parts[1][-1])}"
            if parts[2] == "out_conv":
                out[f"{l}.projection.{parts[3]}"] = v
            else:
                u = parts[2][-1]
                c = parts[3][-1]
                out[f"{l}.residual_layer{u}.convolution{c}.{parts[4]}"] = v
        elif parts[1] == "output_conv1":
            out[f"head.conv1.{parts[2]}"] = v
        elif parts[1] == "output_conv2":
            out[f"head.conv{2 if parts[2] == '0' else 3}.{parts[3]}"] = v
        else:
            raise KeyError(k)
    return out


def hf_config(cfg):
    e, h, o = cfg["encoder"], cfg["head"], cfg["output"]
    return {
        "architectures": ["DepthAnythingForDepthEstimation"],
        "model_type": "depth_anything",
        "backbone_config": {
            "model_type": "dinov2",
            "hidden_size": e["embed_dim"],
            "num_hidden_layers": e["depth"],
            "num_attention_heads": e["heads"],
            "mlp_ratio": e["mlp_hidden"] // e["embed_dim"],
            "patch_size": e["patch"],
            "image_size": e["pos_grid"] * e["patch"],
            "layer_norm_eps": 1e-6,
            "layerscale_value": 1.0,
            "out_indices": [t + 1 for t in e["taps"]],
            "out_features": [f"stage{t + 1}" for t in e["taps"]],
            "apply_layernorm": True,
            "reshape_hidden_states": False,
        },
        "reassemble_hidden_size": e["embed_dim"],
        "fusion_hidden_size": h["features"],
        "neck_hidden_sizes": h["out_channels"],
        "head_hidden_size": h["head_hidden"],
        "reassemble_factors": [4, 2, 1, 0.5],
        "patch_size": e["patch"],
        "depth_estimation_type": o["type"],
        # Published configs (and transformers 5's strict config) have an integer max_depth.
        "max_depth": int(o["max_depth"]) if float(o.get("max_depth", 1)).is_integer() else o["max_depth"],
    }
