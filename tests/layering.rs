//! The library's dependencies point one way (`../shared/design.md`): server → session →
//! {filter, velocity} → sensors; drive → sensors; eval and the CLI on top. A `use` of a
//! module from the wrong floor fails here, naming the file and the module.

use std::path::Path;

/// Each module of the library and the modules of the crate it may use.
const ALLOWED: &[(&str, &[&str])] = &[
    ("sensors", &[]),
    ("units", &[]),
    // how snapshots write long runs of numbers: it uses nothing of the crate
    ("packed", &[]),
    ("calibration", &["sensors", "units", "packed"]),
    ("geo", &["units"]),
    ("filter", &["units", "geo", "packed"]),
    ("velocity", &["sensors", "units", "geo", "packed"]),
    (
        "session",
        &[
            "sensors",
            "calibration",
            "filter",
            "velocity",
            "units",
            "geo",
            "packed",
        ],
    ),
    (
        "server",
        &["sensors", "session", "filter", "velocity", "units", "geo"],
    ),
    ("drive", &["sensors", "calibration", "units", "geo"]),
    (
        "eval",
        &[
            "sensors",
            "calibration",
            "session",
            "filter",
            "velocity",
            "drive",
            "units",
            "geo",
        ],
    ),
];

/// The `crate::NAME` paths a Rust file uses outside comments.
fn crate_paths(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let after = &rest[i + "crate::".len()..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                out.push(name);
            }
            rest = after;
        }
    }
    out
}

fn rust_files(path: &Path, out: &mut Vec<std::path::PathBuf>) {
    if path.is_dir() {
        let mut entries: Vec<_> = std::fs::read_dir(path)
            .expect("read src")
            .map(|e| e.expect("entry").path())
            .collect();
        entries.sort();
        for p in entries {
            rust_files(&p, out);
        }
    } else if path.is_file() && path.extension().is_some_and(|e| e == "rs") {
        out.push(path.to_path_buf());
    }
}

#[test]
fn every_module_uses_only_the_floors_below_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut wrong = Vec::new();
    let mut checked = 0;
    for (module, allowed) in ALLOWED {
        let mut files = Vec::new();
        rust_files(&src.join(module), &mut files);
        rust_files(&src.join(format!("{module}.rs")), &mut files);
        assert!(!files.is_empty(), "no source for module {module}");
        for file in files {
            let text = std::fs::read_to_string(&file).expect("read a source file");
            checked += 1;
            for used in crate_paths(&text) {
                if used != *module && !allowed.contains(&used.as_str()) {
                    wrong.push(format!(
                        "{}: uses crate::{used}",
                        file.strip_prefix(&src).unwrap_or(&file).display()
                    ));
                }
            }
        }
    }
    assert!(checked > 40, "only {checked} files read");
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn a_use_from_the_wrong_floor_is_found() {
    let text = "use crate::drive::Drive; // crate::server in a comment\nlet x = 1;";
    assert_eq!(crate_paths(text), vec!["drive".to_string()]);
}
