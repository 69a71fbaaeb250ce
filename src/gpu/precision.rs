//! Storage precision of the staged operands (`--precision`).
//!
//! The subgroup family's GEMMs, convolutions and attention read their operands (the weights, and
//! the activations they multiply) from textures, and several of them write their outputs into
//! textures for the next one. At `f16` those textures are rgba16float: half the bytes, on every
//! adapter (a core WebGPU storage and sampled format, no `shader-f16` needed), while the kernels
//! load texels as f32 and accumulate in f32 as before. The portable family reads its operands
//! from buffers: at `f16` its Linear weights are held as 16-bit words instead (two to a u32,
//! `kernels::half`), which its GEMM unpacks as it stages them. The storage buffers between
//! kernels stay f32 on both.

use anyhow::{bail, Result};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// Everything in f32.
    #[default]
    F32,
    /// The staged operands (textures) or the portable GEMM's weights in 16-bit floats,
    /// arithmetic in f32. Inference only.
    F16,
}

impl Precision {
    pub fn parse(text: &str) -> Result<Precision> {
        match text.trim() {
            "" | "f32" => Ok(Precision::F32),
            "f16" => Ok(Precision::F16),
            other => bail!("precision '{other}' is not one of f32, f16"),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        }
    }

    /// The format of every texture the kernels stage into.
    pub fn texture_format(self) -> wgpu::TextureFormat {
        match self {
            Precision::F32 => wgpu::TextureFormat::Rgba32Float,
            Precision::F16 => wgpu::TextureFormat::Rgba16Float,
        }
    }

    /// Bytes per texel of those textures.
    pub fn texel_bytes(self) -> u64 {
        match self {
            Precision::F32 => 16,
            Precision::F16 => 8,
        }
    }

    /// A shader's text with its storage textures declared in this precision's format (the
    /// shaders are written for rgba32float; a texture's format is part of its WGSL type).
    pub fn shader_text(self, text: String) -> String {
        match self {
            Precision::F32 => text,
            Precision::F16 => text.replace("texture_storage_2d<rgba32float,", "texture_storage_2d<rgba16float,"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Precision;

    #[test]
    fn names_parse_back_and_f16_rewrites_only_storage_texture_formats() {
        for p in [Precision::F32, Precision::F16] {
            assert_eq!(Precision::parse(p.name()).unwrap(), p);
        }
        assert!(Precision::parse("bf16").unwrap_err().to_string().contains("f32, f16"));
        let text = "var t: texture_storage_2d<rgba32float, write>; // rgba32float staging".to_string();
        assert_eq!(
            Precision::F16.shader_text(text.clone()),
            "var t: texture_storage_2d<rgba16float, write>; // rgba32float staging"
        );
        assert_eq!(Precision::F32.shader_text(text.clone()), text);
    }
}
