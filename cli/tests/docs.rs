//! Every shell block of the README and `docs/` runs as written: each line (but those marked
//! `# slow`, and the `cargo` set-up commands `.ci/run` runs itself) in a scratch folder laid out
//! like the repository's root — `configs/` and `models/` in it, the shared meshes in
//! `../shared` — with this build's `voxtau` first on the `PATH`.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repository() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The lines of every ```` ```sh ```` block of `text`, with their line numbers.
fn shell_lines(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut inside = false;
    for (n, line) in text.lines().enumerate() {
        let trimmed = line.trim_start();
        if trimmed.starts_with("```") {
            inside = !inside && trimmed == "```sh";
            continue;
        }
        if inside {
            out.push((n + 1, line.to_owned()));
        }
    }
    out
}

/// Whether the test runs `line`: a command, quick, and not one of the set-up commands.
fn runs(line: &str) -> bool {
    let t = line.trim();
    !(t.is_empty() || t.starts_with('#') || t.contains("# slow") || t.starts_with("cargo "))
}

#[test]
fn every_shell_block_in_the_readme_and_docs_runs_as_written() {
    let repo = repository();
    let shared = repo.join("../shared");
    if !shared.join("models").is_dir() {
        eprintln!("skipped: the blocks read ../shared/models, which is not here");
        return;
    }
    let mut files = vec![repo.join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(repo.join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    files.extend(docs);
    let root = std::env::temp_dir().join(format!("voxtau-docs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let work = root.join("work");
    std::fs::create_dir_all(&work).unwrap();
    std::os::unix::fs::symlink(shared.canonicalize().unwrap(), root.join("shared")).unwrap();
    for dir in ["configs", "models"] {
        std::os::unix::fs::symlink(repo.join(dir).canonicalize().unwrap(), work.join(dir)).unwrap();
    }
    let bin = Path::new(env!("CARGO_BIN_EXE_voxtau")).parent().unwrap();
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut ran = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        for (n, line) in shell_lines(&text).into_iter().filter(|(_, l)| runs(l)) {
            let o = Command::new("bash")
                .args(["-e", "-o", "pipefail", "-c", &line])
                .current_dir(&work)
                .env("PATH", &path)
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "{}:{n} failed ({}): {line}\n{}",
                file.display(),
                o.status,
                String::from_utf8_lossy(&o.stderr)
            );
            ran += 1;
        }
    }
    // The sequence in docs/cli.md alone has nineteen quick commands.
    assert!(ran >= 19, "only {ran} lines ran");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn shell_lines_are_the_sh_blocks_only() {
    let text =
        "a\n```sh\nvoxtau info g.vol\n# comment\n```\n```python\nx = 1\n```\n```sh\nls\n```\n";
    let lines: Vec<String> = shell_lines(text).into_iter().map(|(_, l)| l).collect();
    assert_eq!(lines, ["voxtau info g.vol", "# comment", "ls"]);
    assert!(runs("voxtau info g.vol"));
    assert!(!runs("# comment"));
    assert!(!runs("voxtau bench trace   # slow"));
    assert!(!runs("cargo test --workspace --locked"));
}
