//! Every tensor a model of a config has, in odgpu's canonical names (the original Depth Anything
//! V2 ones) with PyTorch shapes: what a checkpoint must hold, and what fresh weights are made of.

use super::config::ModelConfig;

/// Every tensor of a model in canonical names with PyTorch shapes, in checkpoint order.
pub fn expected_tensors(cfg: &ModelConfig) -> Vec<(String, Vec<usize>)> {
    let e = &cfg.encoder;
    let h = &cfg.head;
    let (d, p, f) = (e.embed_dim, e.patch, h.features);
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let mut add = |name: String, shape: &[usize]| v.push((name, shape.to_vec()));
    add("pretrained.cls_token".into(), &[1, 1, d]);
    add("pretrained.pos_embed".into(), &[1, e.pos_grid * e.pos_grid + 1, d]);
    add("pretrained.mask_token".into(), &[1, d]);
    add("pretrained.patch_embed.proj.weight".into(), &[d, 3, p, p]);
    add("pretrained.patch_embed.proj.bias".into(), &[d]);
    for i in 0..e.depth {
        let b = format!("pretrained.blocks.{i}");
        for (n, s) in [
            ("norm1.weight", vec![d]),
            ("norm1.bias", vec![d]),
            ("attn.qkv.weight", vec![3 * d, d]),
            ("attn.qkv.bias", vec![3 * d]),
            ("attn.proj.weight", vec![d, d]),
            ("attn.proj.bias", vec![d]),
            ("ls1.gamma", vec![d]),
            ("norm2.weight", vec![d]),
            ("norm2.bias", vec![d]),
            ("mlp.fc1.weight", vec![e.mlp_hidden, d]),
            ("mlp.fc1.bias", vec![e.mlp_hidden]),
            ("mlp.fc2.weight", vec![d, e.mlp_hidden]),
            ("mlp.fc2.bias", vec![d]),
            ("ls2.gamma", vec![d]),
        ] {
            add(format!("{b}.{n}"), &s);
        }
    }
    add("pretrained.norm.weight".into(), &[d]);
    add("pretrained.norm.bias".into(), &[d]);
    let oc = h.out_channels;
    for (i, &c) in oc.iter().enumerate() {
        add(format!("depth_head.projects.{i}.weight"), &[c, d, 1, 1]);
        add(format!("depth_head.projects.{i}.bias"), &[c]);
    }
    add("depth_head.resize_layers.0.weight".into(), &[oc[0], oc[0], 4, 4]);
    add("depth_head.resize_layers.0.bias".into(), &[oc[0]]);
    add("depth_head.resize_layers.1.weight".into(), &[oc[1], oc[1], 2, 2]);
    add("depth_head.resize_layers.1.bias".into(), &[oc[1]]);
    add("depth_head.resize_layers.3.weight".into(), &[oc[3], oc[3], 3, 3]);
    add("depth_head.resize_layers.3.bias".into(), &[oc[3]]);
    for (i, &c) in oc.iter().enumerate() {
        add(format!("depth_head.scratch.layer{}_rn.weight", i + 1), &[f, c, 3, 3]);
    }
    for k in 1..=4 {
        let r = format!("depth_head.scratch.refinenet{k}");
        add(format!("{r}.out_conv.weight"), &[f, f, 1, 1]);
        add(format!("{r}.out_conv.bias"), &[f]);
        for u in 1..=2 {
            for c in 1..=2 {
                add(format!("{r}.resConfUnit{u}.conv{c}.weight"), &[f, f, 3, 3]);
                add(format!("{r}.resConfUnit{u}.conv{c}.bias"), &[f]);
            }
        }
    }
    add("depth_head.scratch.output_conv1.weight".into(), &[f / 2, f, 3, 3]);
    add("depth_head.scratch.output_conv1.bias".into(), &[f / 2]);
    add("depth_head.scratch.output_conv2.0.weight".into(), &[h.head_hidden, f / 2, 3, 3]);
    add("depth_head.scratch.output_conv2.0.bias".into(), &[h.head_hidden]);
    add("depth_head.scratch.output_conv2.2.weight".into(), &[1, h.head_hidden, 1, 1]);
    add("depth_head.scratch.output_conv2.2.bias".into(), &[1]);
    v
}

/// Number of parameters of a model of this config (mask_token included, as PyTorch counts it).
pub fn parameter_count(cfg: &ModelConfig) -> usize {
    expected_tensors(cfg).iter().map(|(_, s)| s.iter().product::<usize>()).sum()
}
