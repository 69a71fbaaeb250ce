//! The shader table: every WGSL file under `shaders/`, compiled into the binary, and the key that
//! names one pipeline (file, entry point, and the constants it is specialised with).

/// Every shader file, by the name kernels use for it.
pub const SHADER_FILES: &[(&str, &str)] = &[
    ("attention", include_str!("../../shaders/attention.wgsl")),
    ("attention_subgroup", include_str!("../../shaders/attention_subgroup.wgsl")),
    ("attention_subgroup_backward", include_str!("../../shaders/attention_subgroup_backward.wgsl")),
    ("conv2d", include_str!("../../shaders/conv2d.wgsl")),
    ("conv2d_subgroup", include_str!("../../shaders/conv2d_subgroup.wgsl")),
    ("conv2d_subgroup_weight", include_str!("../../shaders/conv2d_subgroup_weight.wgsl")),
    ("conv_transpose2d", include_str!("../../shaders/conv_transpose2d.wgsl")),
    ("elementwise", include_str!("../../shaders/elementwise.wgsl")),
    ("half", include_str!("../../shaders/half.wgsl")),
    ("layernorm", include_str!("../../shaders/layernorm.wgsl")),
    ("layernorm_subgroup", include_str!("../../shaders/layernorm_subgroup.wgsl")),
    ("loss", include_str!("../../shaders/loss.wgsl")),
    ("matmul", include_str!("../../shaders/matmul.wgsl")),
    ("matmul_pack", include_str!("../../shaders/matmul_pack.wgsl")),
    ("matmul_subgroup", include_str!("../../shaders/matmul_subgroup.wgsl")),
    ("matmul_tiled", include_str!("../../shaders/matmul_tiled.wgsl")),
    ("optim", include_str!("../../shaders/optim.wgsl")),
    ("reduce", include_str!("../../shaders/reduce.wgsl")),
    ("resample", include_str!("../../shaders/resample.wgsl")),
    ("softmax", include_str!("../../shaders/softmax.wgsl")),
    ("stereo", include_str!("../../shaders/stereo.wgsl")),
    ("tokens", include_str!("../../shaders/tokens.wgsl")),
];

/// Pieces several shader files share (WGSL has no includes), each placed where a file has the
/// line `//@INCLUDE <name>`.
pub const SHARED_SNIPPETS: &[(&str, &str)] = &[
    ("attention_params", include_str!("../../shaders/common/attention_params.wgsl")),
    ("erf", include_str!("../../shaders/common/erf.wgsl")),
    ("half_bits", include_str!("../../shaders/common/half_bits.wgsl")),
    ("im2col_load", include_str!("../../shaders/common/im2col_load.wgsl")),
    ("udiv", include_str!("../../shaders/common/udiv.wgsl")),
];

/// A shader file's text with its `//@INCLUDE` lines replaced by the snippets they name.
pub fn shader_text(name: &str) -> String {
    let text = SHADER_FILES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
        .unwrap_or_else(|| panic!("no shader file named {name}"));
    text.lines()
        .map(|line| match line.trim().strip_prefix("//@INCLUDE ") {
            Some(snippet) => SHARED_SNIPPETS
                .iter()
                .find(|(n, _)| *n == snippet.trim())
                .map(|(_, t)| *t)
                .unwrap_or_else(|| panic!("{name}.wgsl includes an unknown snippet '{snippet}'")),
            None => line,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Code generated for a `//@GENERATED` line: a builder and its arguments. Keys compare and hash
/// by the arguments (the file and entry point fix the builder), so finding a cached pipeline
/// never builds the (large, unrolled) code again.
#[derive(Clone, Copy, Debug)]
pub struct Generated {
    pub build: fn([u32; 4]) -> String,
    pub args: [u32; 4],
}

impl PartialEq for Generated {
    fn eq(&self, other: &Generated) -> bool {
        self.args == other.args
    }
}

impl Eq for Generated {}

impl std::hash::Hash for Generated {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        self.args.hash(h)
    }
}

/// Names one pipeline. `consts` is WGSL placed before the file (e.g. `const SG: u32 = 8u;`);
/// `generated` builds the code that replaces the line `//@GENERATED` in the file (unrolled code
/// that WGSL cannot express as a loop, such as subgroup broadcasts from constant lanes).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct KernelKey {
    pub file: &'static str,
    pub entry: &'static str,
    pub consts: String,
    pub generated: Option<Generated>,
}

pub struct ShaderSource {
    pub text: String,
}

impl KernelKey {
    pub fn new(file: &'static str, entry: &'static str) -> KernelKey {
        KernelKey { file, entry, consts: String::new(), generated: None }
    }

    pub fn with_consts(mut self, consts: String) -> KernelKey {
        self.consts = consts;
        self
    }

    pub fn with_generated(mut self, build: fn([u32; 4]) -> String, args: [u32; 4]) -> KernelKey {
        self.generated = Some(Generated { build, args });
        self
    }

    /// The specialisation in a few words: its constants (`SG=4 ROWS=16`) and the generator's
    /// arguments, for compile reports.
    pub fn variant(&self) -> String {
        let mut parts: Vec<String> = self
            .consts
            .lines()
            .filter_map(|l| {
                let l = l.trim().strip_prefix("const ")?;
                let (name, rest) = l.split_once(':')?;
                let value = rest.split_once('=')?.1.trim().trim_end_matches(';').trim_end_matches('u');
                Some(format!("{}={value}", name.trim()))
            })
            .collect();
        if let Some(g) = &self.generated {
            parts.push(format!("generated {:?}", g.args));
        }
        parts.join(" ")
    }

    pub fn source(&self) -> ShaderSource {
        let body = shader_text(self.file);
        // A file with one generated entry point marks its body `//@GENERATED`; a file with
        // several marks each `//@GENERATED <entry>`, and this key's module leaves the other
        // entries' bodies empty (they are not this pipeline's, and would only cost compile time).
        let body = match &self.generated {
            Some(g) => {
                let code = (g.build)(g.args);
                body.lines()
                    .map(|line| match line.trim().strip_prefix("//@GENERATED") {
                        Some(name) if name.trim().is_empty() || name.trim() == self.entry => code.as_str(),
                        Some(_) => "",
                        None => line,
                    })
                    .collect::<Vec<_>>()
                    .join("\n")
            }
            None => body,
        };
        ShaderSource { text: format!("{}\n{}", self.consts, body) }
    }
}
