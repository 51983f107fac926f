//! The crate's modules import only leftward in the data flow (ARCHITECTURE.md, rules of the
//! house): foundations first, then the stages in pipeline order, then what knows every stage.
//! Read from the sources, so a new `use crate::…` that points rightward fails here with the
//! file and line.

use std::path::{Path, PathBuf};

/// Every top-level module of `src/`, leftmost first. A module may use the ones before it.
#[rustfmt::skip]
const LAYERS: &[&str] = &[
    "error", "table", "limits", "progress", "rng", "linalg", "gpu", "geom", "io", "interrupt", "robot", "kernels", "human", "task", // foundations
    "capture", "synth", "recon", "retarget", "contactopt", "sim", "dro", "demogen", "policy", // stages, in data-flow order
    "view", // pictures of any stage
    "bench", // measures every stage
    "run",   // the whole pipeline, its report and sweeps
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// `(line number, module)` of every `crate::module` a file's non-test code names, doc and
/// comment lines left out (they may point anywhere).
fn imports(text: &str) -> Vec<(usize, String)> {
    let mut found = Vec::new();
    for (number, line) in text.lines().enumerate() {
        let code = line.trim_start();
        if code.starts_with("#[cfg(test)]") {
            break; // test modules sit at the end of a file and may use anything
        }
        if code.starts_with("//") {
            continue;
        }
        let code = code.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(at) = rest.find("crate::") {
            rest = &rest[at + "crate::".len()..];
            let names: Vec<&str> = if let Some(group) = rest.strip_prefix('{') {
                // `crate::{a, b::c}`: the first segment of each item.
                group
                    .split('}')
                    .next()
                    .unwrap_or("")
                    .split(',')
                    .map(|s| s.trim().split("::").next().unwrap_or(""))
                    .collect()
            } else {
                vec![rest.split(|c: char| !(c.is_alphanumeric() || c == '_')).next().unwrap_or("")]
            };
            found.extend(names.into_iter().filter(|n| !n.is_empty()).map(|n| (number + 1, n.to_string())));
        }
    }
    found
}

#[test]
fn modules_import_only_leftward_in_the_data_flow() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut wrong = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for file in &files {
        let relative = file.strip_prefix(&src).unwrap();
        let module =
            relative.components().next().unwrap().as_os_str().to_string_lossy().trim_end_matches(".rs").to_string();
        if matches!(module.as_str(), "lib" | "main") || relative.file_name().is_some_and(|n| n == "tests.rs") {
            continue;
        }
        seen.insert(module.clone());
        let Some(rank) = LAYERS.iter().position(|m| *m == module) else {
            wrong.push(format!("{}: module {module} is not in LAYERS; place it in the data flow", relative.display()));
            continue;
        };
        for (line, used) in imports(&std::fs::read_to_string(file).unwrap()) {
            if used == module || matches!(used.as_str(), "Result" | "Error" | "Backend") {
                continue; // itself, and the crate root's re-exports of error and gpu types
            }
            match LAYERS.iter().position(|m| *m == used) {
                Some(r) if r < rank => {}
                Some(_) => {
                    wrong.push(format!("{}:{line}: {module} uses {used}, which is right of it", relative.display()))
                }
                None => wrong.push(format!(
                    "{}:{line}: {module} uses crate::{used}, not a module of LAYERS",
                    relative.display()
                )),
            }
        }
    }
    assert!(wrong.is_empty(), "imports against the data flow:\n{}", wrong.join("\n"));
    // The check reads what it should: every layer exists.
    for module in LAYERS {
        assert!(seen.contains(*module), "no module {module} under src/");
    }
}

#[test]
fn the_import_reader_finds_grouped_and_nested_paths() {
    let text = "use crate::{geom::TriMesh, robot};\nlet a = crate::sim::run(); // crate::bench\n/// [`crate::recon`]\n#[cfg(test)]\nuse crate::bench;";
    let found: Vec<(usize, String)> = imports(text);
    assert_eq!(found, vec![(1, "geom".into()), (1, "robot".into()), (2, "sim".into())]);
}

/// Library code (everything in `src/` but `main.rs` and test modules) stops on bad input with an
/// error, never a panic: no `.unwrap()`, no `todo!` / `unimplemented!` / `dbg!`; an `.expect`
/// states, in a literal message, the invariant that makes it impossible to fail (a value built a
/// line earlier, a list checked not to be empty), never a property of user data. Read from the
/// sources, so a new `.unwrap()` fails here with its file and line.
#[test]
fn library_code_has_no_unwrap_and_every_expect_states_its_invariant() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut wrong = Vec::new();
    let mut expects = 0;
    for file in &files {
        let relative = file.strip_prefix(&src).unwrap();
        if relative == Path::new("main.rs") || relative.file_name().is_some_and(|n| n == "tests.rs") {
            continue;
        }
        let text = std::fs::read_to_string(file).unwrap();
        // A file's test module comes last (the house style); everything after it is test code.
        let library = text.split("#[cfg(test)]").next().unwrap_or("");
        for (n, line) in library.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for banned in [".unwrap()", "todo!(", "unimplemented!(", "dbg!(", "unwrap_unchecked("] {
                if code.contains(banned) {
                    wrong.push(format!("{}:{}: {banned} in library code: {}", relative.display(), n + 1, line.trim()));
                }
            }
            for (at, _) in code.match_indices(".expect(") {
                expects += 1;
                let message = code[at + ".expect(".len()..].trim_start();
                if !message.starts_with('"') || message.starts_with("\"\"") {
                    wrong.push(format!(
                        "{}:{}: .expect without a literal message naming its invariant: {}",
                        relative.display(),
                        n + 1,
                        line.trim()
                    ));
                }
            }
        }
    }
    assert!(expects > 0, "the scan found no .expect at all: is it reading the sources?");
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}
