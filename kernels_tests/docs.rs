//! The docs stay true: every relative link in README.md and docs/ resolves, and every `odgpu
//! SUBCOMMAND --flag` in their code blocks names a subcommand and flags its `--help` lists. (The
//! Python snippets' `odgpu.` names are checked by python/tests/test_docs.py.)

use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// README.md and every page in docs/.
fn pages() -> Vec<PathBuf> {
    let mut v = vec![root().join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    assert!(docs.len() >= 9, "docs/ has {} pages", docs.len());
    v.extend(docs);
    v
}

/// The targets of the page's markdown links `[text](target)`.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find("](") {
        rest = &rest[i + 2..];
        if let Some(end) = rest.find(')') {
            out.push(rest[..end].to_string());
        }
    }
    out
}

#[test]
fn every_relative_link_in_the_readme_and_docs_resolves() {
    let mut bad = Vec::new();
    let mut checked = 0;
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for target in links(&text) {
            if target.starts_with("http://") || target.starts_with("https://") || target.starts_with('#') {
                continue;
            }
            let file = target.split('#').next().unwrap();
            checked += 1;
            if !page.parent().unwrap().join(file).exists() {
                bad.push(format!("{}: {target}", page.display()));
            }
        }
    }
    assert!(bad.is_empty(), "links to nothing: {bad:#?}");
    assert!(checked > 15, "only {checked} relative links checked");
}

/// The command lines of the page's code blocks (not Python's), continuation lines joined and
/// comments cut, that run odgpu: its arguments, from the first after the binary.
fn odgpu_commands(text: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let mut in_block = false;
    let mut python = false;
    let mut joined = String::new();
    for line in text.lines() {
        if let Some(tag) = line.trim_start().strip_prefix("```") {
            in_block = !in_block;
            python = in_block && tag.trim() == "python";
            continue;
        }
        if !in_block || python {
            continue;
        }
        let code = line.split(" #").next().unwrap();
        if let Some(head) = code.trim_end().strip_suffix('\\') {
            joined.push_str(head);
            joined.push(' ');
            continue;
        }
        joined.push_str(code);
        let words: Vec<String> = joined.split_whitespace().map(str::to_string).collect();
        joined.clear();
        // VAR=value prefixes, then the program: odgpu itself, cargo run -- ..., or a launcher.
        let start = words.iter().position(|w| !w.contains('=') || w.starts_with('-')).unwrap_or(words.len());
        let Some(program) = words.get(start) else { continue };
        let args_at = if program == "odgpu" || program.ends_with("/odgpu") {
            Some(start + 1)
        } else if program == "cargo" && words.get(start + 1).is_some_and(|w| w == "run") {
            words.iter().position(|w| w == "--").map(|i| i + 1)
        } else if ["mpirun", "srun", "time"].contains(&program.as_str()) {
            words.iter().position(|w| w == "odgpu" || w.ends_with("/odgpu")).map(|i| i + 1)
        } else {
            None
        };
        if let Some(i) = args_at {
            out.push(words[i.min(words.len())..].to_vec());
        }
    }
    out
}

fn help(words: &[&str]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu")).args(words).arg("--help").output().unwrap();
    assert!(out.status.success(), "odgpu {words:?} --help: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Whether `help` lists `flag` (as itself, not as the start of a longer flag).
fn lists(help: &str, flag: &str) -> bool {
    help.match_indices(flag).any(|(i, _)| {
        let next = help[i + flag.len()..].chars().next();
        !next.is_some_and(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    })
}

#[test]
fn every_odgpu_command_in_the_docs_names_a_subcommand_and_flags_it_has() {
    let global = help(&[]);
    let mut helps: HashMap<Vec<String>, String> = HashMap::new();
    let mut bad = Vec::new();
    let mut checked = 0;
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for args in odgpu_commands(&text) {
            let mut words = args.iter().map(String::as_str).peekable();
            let mut command = Vec::new();
            let mut flags = Vec::new();
            // Global options before the subcommand.
            while let Some(w) = words.next() {
                if w == "--adapter" || w == "--limits" {
                    words.next();
                } else if w.starts_with("--") {
                    flags.push(w.to_string());
                } else {
                    command.push(w.to_string());
                    break;
                }
            }
            if command.is_empty() {
                continue;
            }
            // bench has subcommands of its own.
            if command[0] == "bench" {
                if let Some(w) = words.next() {
                    command.push(w.to_string());
                }
            }
            flags.extend(
                words.filter(|w| w.starts_with("--") && *w != "--").map(|w| w.split('=').next().unwrap().to_string()),
            );
            let key = command.clone();
            let text = helps.entry(key).or_insert_with(|| {
                let words: Vec<&str> = command.iter().map(String::as_str).collect();
                let out = std::process::Command::new(env!("CARGO_BIN_EXE_odgpu"))
                    .args(&words)
                    .arg("--help")
                    .output()
                    .unwrap();
                if out.status.success() {
                    String::from_utf8_lossy(&out.stdout).into_owned()
                } else {
                    String::new()
                }
            });
            if text.is_empty() {
                bad.push(format!("{}: `odgpu {}`: no such subcommand", page.display(), command.join(" ")));
                continue;
            }
            for f in flags {
                checked += 1;
                if f != "--help" && !lists(text, &f) && !lists(&global, &f) {
                    bad.push(format!("{}: `odgpu {}` has no {f}", page.display(), command.join(" ")));
                }
            }
        }
    }
    assert!(bad.is_empty(), "the docs name what odgpu does not have: {bad:#?}");
    assert!(checked > 50, "only {checked} flags checked");
}

#[test]
fn the_docs_check_finds_a_flag_that_does_not_exist() {
    let cmds = odgpu_commands("```sh\nodgpu infer --model m \\\n    --no-such-flag x   # comment --also\n```\n");
    assert_eq!(cmds, vec![vec!["infer", "--model", "m", "--no-such-flag", "x"]]);
    let h = help(&["infer"]);
    assert!(lists(&h, "--model") && !lists(&h, "--no-such-flag") && !lists(&h, "--mod"));
    assert!(Path::new(&root().join("docs")).is_dir());
}
