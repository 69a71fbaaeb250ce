//! The shader table: every WGSL file under `shaders/`, compiled into the binary, and the key that
//! names one pipeline (file, entry point, and the constants it is specialised with).

/// Every shader file, by the name kernels use for it.
pub const SHADER_FILES: &[(&str, &str)] = &[
    ("attention", include_str!("../../shaders/attention.wgsl")),
    ("attention_subgroup", include_str!("../../shaders/attention_subgroup.wgsl")),
    ("conv2d", include_str!("../../shaders/conv2d.wgsl")),
    ("conv_transpose2d", include_str!("../../shaders/conv_transpose2d.wgsl")),
    ("elementwise", include_str!("../../shaders/elementwise.wgsl")),
    ("layernorm", include_str!("../../shaders/layernorm.wgsl")),
    ("loss", include_str!("../../shaders/loss.wgsl")),
    ("matmul", include_str!("../../shaders/matmul.wgsl")),
    ("matmul_pack", include_str!("../../shaders/matmul_pack.wgsl")),
    ("matmul_subgroup", include_str!("../../shaders/matmul_subgroup.wgsl")),
    ("optim", include_str!("../../shaders/optim.wgsl")),
    ("reduce", include_str!("../../shaders/reduce.wgsl")),
    ("resample", include_str!("../../shaders/resample.wgsl")),
    ("softmax", include_str!("../../shaders/softmax.wgsl")),
    ("tokens", include_str!("../../shaders/tokens.wgsl")),
];

pub fn shader_text(name: &str) -> &'static str {
    SHADER_FILES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
        .unwrap_or_else(|| panic!("no shader file named {name}"))
}

/// Names one pipeline. `consts` is WGSL placed before the file (e.g. `const SG: u32 = 8u;`);
/// `generated` replaces the line `//@GENERATED` in the file (unrolled code that WGSL cannot
/// express as a loop, such as subgroup broadcasts from constant lanes).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct KernelKey {
    pub file: &'static str,
    pub entry: &'static str,
    pub consts: String,
    pub generated: String,
}

pub struct ShaderSource {
    pub text: String,
}

impl KernelKey {
    pub fn new(file: &'static str, entry: &'static str) -> KernelKey {
        KernelKey { file, entry, consts: String::new(), generated: String::new() }
    }

    pub fn with_consts(mut self, consts: String) -> KernelKey {
        self.consts = consts;
        self
    }

    pub fn with_generated(mut self, generated: String) -> KernelKey {
        self.generated = generated;
        self
    }

    pub fn source(&self) -> ShaderSource {
        let body = shader_text(self.file);
        let body =
            if self.generated.is_empty() { body.to_string() } else { body.replace("//@GENERATED", &self.generated) };
        ShaderSource { text: format!("{}\n{}", self.consts, body) }
    }
}
