//! The numeric core (`linalg`, `align`, `gp`, `robot`) must not depend on tonic, sqlx or
//! tokio: it is reusable without the service, and testable without a runtime.

use std::path::Path;

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn the_numeric_core_never_names_tonic_sqlx_or_tokio() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut offenders = Vec::new();
    for module in ["linalg", "align", "gp", "robot", "work.rs"] {
        let dir = root.join(module);
        let mut files = Vec::new();
        if dir.is_file() {
            files.push(dir);
        } else {
            assert!(dir.is_dir(), "{module} exists");
            rust_files(&dir, &mut files);
        }
        for file in files {
            let text = std::fs::read_to_string(&file).unwrap();
            for (n, line) in text.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                // Whole path segments only ("monotonic" is fine, `tonic::` is not).
                let segments: Vec<&str> = code
                    .split(|c: char| !(c.is_alphanumeric() || c == '_'))
                    .collect();
                let banned_crate = ["tonic", "sqlx", "tokio"]
                    .iter()
                    .any(|b| segments.contains(b));
                let banned_module = ["crate::service", "crate::store", "crate::server"]
                    .iter()
                    .any(|b| code.contains(b));
                if banned_crate || banned_module {
                    offenders.push(format!("{}:{}: {}", file.display(), n + 1, line.trim()));
                }
            }
        }
    }
    assert!(offenders.is_empty(), "{offenders:#?}");
}
