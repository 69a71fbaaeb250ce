//! The layering test: every `crate::…` and `super::…` path in src/ (comments and string literals
//! left out) is checked against `crate::LAYERS`, the files within each module against circles,
//! and `wgpu::` against the gpu layer. The binary's command line (src/cli, src/main.rs) stands
//! above every layer and is not read.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The source with comments, string literals and char literals blanked (newlines kept, so
/// line numbers hold).
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let blank = |out: &mut String, s: &[u8]| {
        for &c in s {
            out.push(if c == b'\n' { '\n' } else { ' ' });
        }
    };
    while i < b.len() {
        let rest = &b[i..];
        if rest.starts_with(b"//") {
            let end = rest.iter().position(|&c| c == b'\n').unwrap_or(rest.len());
            blank(&mut out, &rest[..end]);
            i += end;
        } else if rest.starts_with(b"/*") {
            let end = rest.windows(2).position(|w| w == b"*/").map_or(rest.len(), |p| p + 2);
            blank(&mut out, &rest[..end]);
            i += end;
        } else if rest[0] == b'r'
            && (rest.get(1) == Some(&b'"') || rest.get(1) == Some(&b'#'))
            && (i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_'))
        {
            // A raw string: r"…", r#"…"#, …
            let hashes = rest[1..].iter().take_while(|&&c| c == b'#').count();
            if rest.get(1 + hashes) != Some(&b'"') {
                out.push(rest[0] as char);
                i += 1;
                continue;
            }
            let close: Vec<u8> = std::iter::once(b'"').chain(std::iter::repeat_n(b'#', hashes)).collect();
            let body = 2 + hashes;
            let end = rest[body..]
                .windows(close.len())
                .position(|w| w == close.as_slice())
                .map_or(rest.len(), |p| body + p + close.len());
            blank(&mut out, &rest[..end]);
            i += end;
        } else if rest[0] == b'"' {
            let mut j = 1;
            while j < rest.len() && rest[j] != b'"' {
                j += if rest[j] == b'\\' { 2 } else { 1 };
            }
            let end = (j + 1).min(rest.len());
            blank(&mut out, &rest[..end]);
            i += end;
        } else if rest[0] == b'\'' {
            // A char literal ('x', '\n', '\'', '\u{1}'), not a lifetime ('a).
            let end = if rest.get(1) == Some(&b'\\') {
                rest[2..].iter().position(|&c| c == b'\'').map(|p| p + 3)
            } else {
                let ch = text[i + 1..].chars().next().map_or(1, char::len_utf8);
                (rest.get(1 + ch) == Some(&b'\'')).then_some(ch + 2)
            };
            match end {
                Some(e) => {
                    blank(&mut out, &rest[..e]);
                    i += e;
                }
                None => {
                    out.push('\'');
                    i += 1;
                }
            }
        } else {
            let ch = text[i..].chars().next().unwrap();
            out.push(ch);
            i += ch.len_utf8();
        }
    }
    out
}

/// The first identifier of each path that starts at `at` (after `crate::` or `super::`): one,
/// or each top-level item of a `{…}` group.
fn heads(code: &str, at: usize) -> Vec<String> {
    let rest = &code[at..];
    let ident =
        |s: &str| s.trim_start().chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect::<String>();
    if !rest.starts_with('{') {
        return vec![ident(rest)];
    }
    let mut depth = 0;
    let mut items = Vec::new();
    let mut start = 1;
    for (k, c) in rest.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => {
                depth -= 1;
                if depth == 0 {
                    items.push(ident(&rest[start..k]));
                    break;
                }
            }
            ',' if depth == 1 => {
                items.push(ident(&rest[start..k]));
                start = k + 1;
            }
            _ => {}
        }
    }
    items.into_iter().filter(|s| !s.is_empty()).collect()
}

/// One path a file names: the line and the module path it resolves to (from the crate root).
struct Use {
    line: usize,
    target: Vec<String>,
}

/// Every `crate::x` and `super::…::x` path in `code`, resolved from the file's module `module`.
fn uses(code: &str, module: &[String]) -> Vec<Use> {
    let line_of = |at: usize| code[..at].matches('\n').count() + 1;
    let mut out = Vec::new();
    let is_start =
        |at: usize| at == 0 || !code[..at].ends_with(|c: char| c.is_ascii_alphanumeric() || c == '_' || c == ':');
    for (at, _) in code.match_indices("crate::") {
        if is_start(at) {
            for h in heads(code, at + 7).into_iter().filter(|h| !h.is_empty()) {
                out.push(Use { line: line_of(at), target: vec![h] });
            }
        }
    }
    // `super` inside an inline module (`mod tests { … }`) is the file's own module.
    let inline = inline_modules(code);
    for (at, _) in code.match_indices("super::") {
        if !is_start(at) {
            continue;
        }
        let mut base = module.to_vec();
        base.extend(inline.iter().filter(|(r, _)| r.contains(&at)).map(|(_, name)| name.clone()));
        let mut p = at;
        while code[p..].starts_with("super::") {
            base.pop();
            p += 7;
        }
        for h in heads(code, p) {
            if h.is_empty() || h == "super" || h == "self" {
                continue;
            }
            let mut t = base.clone();
            t.push(h);
            out.push(Use { line: line_of(at), target: t });
        }
    }
    out
}

/// The byte ranges and names of the inline modules (`mod name { … }`) in `code`.
fn inline_modules(code: &str) -> Vec<(std::ops::Range<usize>, String)> {
    let mut out = Vec::new();
    for (at, _) in code.match_indices("mod ") {
        if at > 0 && code[..at].ends_with(|c: char| c.is_ascii_alphanumeric() || c == '_') {
            continue;
        }
        let rest = &code[at + 4..];
        let name: String = rest.trim_start().chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
        let after = rest.trim_start()[name.len()..].trim_start();
        if name.is_empty() || !after.starts_with('{') {
            continue;
        }
        let open = code.len() - after.len();
        let mut depth = 0;
        for (k, c) in code[open..].char_indices() {
            match c {
                '{' => depth += 1,
                '}' => {
                    depth -= 1;
                    if depth == 0 {
                        out.push((open..open + k, name.clone()));
                        break;
                    }
                }
                _ => {}
            }
        }
    }
    out
}

/// The module path of a file under src/ (src/kernels/matmul.rs: kernels, matmul;
/// src/kernels/mod.rs: kernels).
fn module_of(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel.with_extension("").iter().map(|p| p.to_string_lossy().into_owned()).collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts
}

fn library_files() -> Vec<(PathBuf, Vec<String>, String)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    let mut stack = vec![root.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(&root).unwrap().to_path_buf();
            let outside = ["main.rs", "lib.rs", "layering.rs"].iter().any(|f| rel == Path::new(f));
            if rel.starts_with("cli") || outside {
                continue;
            }
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&p).unwrap();
                files.push((rel.clone(), module_of(&rel), code_only(&text)));
            }
        }
    }
    files.sort();
    files
}

/// Every use of a module by another that `crate::LAYERS` does not allow (only lower rows), and
/// every module missing from the table.
fn upward_uses(files: &[(PathBuf, Vec<String>, String)], layers: &[&[&str]]) -> Vec<String> {
    let row = |m: &str| layers.iter().position(|r| r.contains(&m));
    let mut bad = Vec::new();
    for (rel, module, code) in files {
        let from = &module[0];
        let Some(r) = row(from) else {
            bad.push(format!("src/{}: module {from} is in no row of crate::LAYERS", rel.display()));
            continue;
        };
        for u in uses(code, module) {
            let to = &u.target[0];
            if to == from || to == "self" {
                continue;
            }
            // Rows counted from 1 at the bottom, as docs/development.md's table has them.
            match row(to) {
                Some(t) if t < r => {}
                Some(t) => bad.push(format!(
                    "src/{}:{}: {from} (row {}) uses {to} (row {})",
                    rel.display(),
                    u.line,
                    r + 1,
                    t + 1
                )),
                None => {
                    bad.push(format!("src/{}:{}: {from} (row {}) uses {to} (in no row)", rel.display(), u.line, r + 1))
                }
            }
        }
    }
    bad
}

/// The files that hold a type the other files of their module add methods to, one job a file
/// (gpu/device.rs holds `Gpu`; recorder.rs, transfer.rs, pipelines.rs, profile.rs and guard.rs
/// each add an `impl Gpu`). A sibling's use of such a file names the type it extends and is not
/// counted in circles; the file's own uses of its siblings are.
const EXTENDED: &[(&str, &str)] = &[("gpu", "device")];

/// The circles among the files of each module: file a uses file b (`super::b`, `crate::m::b`)
/// and b, through any others, uses a. A mod.rs's own `mod` and `pub use` lines are not uses.
fn circles(files: &[(PathBuf, Vec<String>, String)]) -> Vec<String> {
    let mut graph: BTreeMap<(String, String), BTreeSet<String>> = BTreeMap::new();
    for (rel, module, code) in files {
        let top = module[0].clone();
        let me = module.get(1).cloned().unwrap_or_else(|| "mod".to_string());
        let is_mod = rel.file_name().is_some_and(|n| n == "mod.rs") && module.len() == 1;
        let code: String = code
            .lines()
            .map(|l| {
                let t = l.trim_start();
                let declaration = t.starts_with("pub mod ") || t.starts_with("mod ") || t.starts_with("pub use ");
                if is_mod && declaration {
                    ""
                } else {
                    l
                }
            })
            .collect::<Vec<_>>()
            .join("\n");
        let siblings: BTreeSet<String> =
            files.iter().filter(|(_, m, _)| m[0] == top && m.len() >= 2).map(|(_, m, _)| m[1].clone()).collect();
        let entry = graph.entry((top.clone(), me.clone())).or_default();
        for u in uses(&code, module) {
            if u.target[0] != top {
                continue;
            }
            let to = match u.target.get(1) {
                Some(f) if siblings.contains(f) => f.clone(),
                // An item of the module's mod.rs.
                Some(_) | None => "mod".to_string(),
            };
            let extends = EXTENDED.contains(&(top.as_str(), to.as_str()));
            if to != me && !extends {
                entry.insert(to);
            }
        }
    }
    let mut found = Vec::new();
    for ((top, start), _) in graph.iter() {
        // A path back to `start` from one of its uses: breadth first, remembering the parent.
        let mut parent: BTreeMap<String, String> = BTreeMap::new();
        let mut queue: Vec<String> = graph[&(top.clone(), start.clone())].iter().cloned().collect();
        for q in &queue {
            parent.insert(q.clone(), start.clone());
        }
        let mut k = 0;
        while k < queue.len() {
            let at = queue[k].clone();
            k += 1;
            if at == *start {
                let mut path = vec![start.clone()];
                let mut p = parent[start].clone();
                while p != *start {
                    path.push(p.clone());
                    p = parent[&p].clone();
                }
                path.push(start.clone());
                path.reverse();
                let circle = format!("{top}: {}", path.join(" -> "));
                found.push(circle);
                break;
            }
            for next in graph.get(&(top.clone(), at.clone())).into_iter().flatten() {
                if !parent.contains_key(next) {
                    parent.insert(next.clone(), at.clone());
                    queue.push(next.clone());
                }
            }
        }
    }
    found
}

#[test]
fn every_module_uses_only_the_layers_below_it() {
    let bad = upward_uses(&library_files(), crate::LAYERS);
    assert!(bad.is_empty(), "uses that crate::LAYERS does not allow:\n{}", bad.join("\n"));
}

#[test]
fn no_files_of_a_module_use_each_other_in_a_circle() {
    let found = circles(&library_files());
    assert!(found.is_empty(), "circles among a module's files:\n{}", found.join("\n"));
}

#[test]
fn only_the_gpu_layer_names_wgpu() {
    let mut bad = Vec::new();
    for (rel, module, code) in library_files() {
        if module[0] == "gpu" {
            continue;
        }
        for (n, line) in code.lines().enumerate() {
            if line.contains("wgpu::") {
                bad.push(format!("src/{}:{}: {}", rel.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(bad.is_empty(), "wgpu named outside src/gpu:\n{}", bad.join("\n"));
}

/// The checks themselves: an upward use, a circle and a use hidden in a comment or a string.
#[test]
fn the_checks_find_what_they_look_for() {
    let f = |path: &str, code: &str| {
        let rel = PathBuf::from(path);
        let m = module_of(&rel);
        (rel, m, code_only(code))
    };
    let layers: &[&[&str]] = &[&["io"], &["gpu"], &["kernels"]];
    let tree = [
        f("gpu/device.rs", "use crate::io::write_atomic;\n// crate::kernels in a comment\nlet s = \"crate::kernels\";"),
        f("io/mod.rs", "use crate::{gpu::Gpu, io::x};"),
        f("kernels/matmul.rs", "use super::attention::fused;"),
        f("kernels/attention.rs", "fn f() { super::matmul::pack(); let c = '\"'; }"),
        f("kernels/mod.rs", "pub mod attention;\npub mod matmul;\npub use matmul::pack;"),
    ];
    let bad = upward_uses(&tree, layers);
    assert_eq!(bad, vec!["src/io/mod.rs:1: io (row 1) uses gpu (row 2)".to_string()], "{bad:?}");
    let found = circles(&tree);
    assert_eq!(
        found,
        vec![
            "kernels: attention -> matmul -> attention".to_string(),
            "kernels: matmul -> attention -> matmul".to_string()
        ]
    );
    let lifetimes = code_only("fn f<'a>(x: &'a str) -> char { 'x' } // crate::gpu");
    assert!(lifetimes.contains("<'a>") && !lifetimes.contains("'x'") && !lifetimes.contains("crate"), "{lifetimes}");
}
