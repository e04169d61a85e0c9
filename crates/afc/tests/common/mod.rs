//! Helpers shared by the test binaries that run the real processes (`runtime`, `can`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use serde_json::Value;

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn afc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_afc"))
}

/// kill(2): sends `sig` to `pid`; the return value of the call.
pub fn kill(pid: i32, sig: i32) -> i32 {
    // SAFETY: kill(2) touches no memory of ours; a stale pid is an error return, not UB.
    unsafe { libc::kill(pid, sig) }
}

/// This process's effective user id.
pub fn euid() -> u32 {
    // SAFETY: geteuid(2) takes no arguments and cannot fail.
    unsafe { libc::geteuid() }
}

pub fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"))
}

/// A copy of a shipped config with its own deployment name (`PREFIX-NAME-PID`), `replace`
/// applied and `extra` TOML appended: (config, run directory, deployment).
pub fn test_config(
    prefix: &str,
    base: &str,
    name: &str,
    replace: &[(&str, &str)],
    extra: &str,
) -> (PathBuf, PathBuf, String) {
    let deployment = format!("{prefix}-{name}-{}", std::process::id());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(&deployment);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut text = std::fs::read_to_string(root().join("configs").join(format!("{base}.toml"))).unwrap();
    for (a, b) in replace {
        assert!(text.contains(a), "{base}.toml has no `{a}`");
        text = text.replace(a, b);
    }
    let cfg = dir.join("config.toml");
    std::fs::write(&cfg, format!("{text}\n[deployment]\nname = \"{deployment}\"\n{extra}\n")).unwrap();
    (cfg, dir.join("run"), deployment)
}

/// `afc run CFG --out OUT --json ARGS...` with `env`, stdout and stderr piped.
pub fn spawn_run(cfg: &Path, out: &Path, args: &[&str], env: &[(&str, &str)]) -> Child {
    afc()
        .arg("run")
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .arg("--json")
        .args(args)
        .envs(env.iter().copied())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The pid of a role process started for `cfg`, found in /proc.
pub fn pid_of(role: &str, cfg: &Path) -> Option<i32> {
    let needle = format!("\0{role}\0{}\0", cfg.display());
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else { continue };
        if let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline"))
            && format!("\0{}", String::from_utf8_lossy(&cmd)).contains(&needle)
        {
            return Some(pid);
        }
    }
    None
}

/// Waits for `afc run` to end successfully; its JSON summary.
pub fn finish_run(child: Child) -> afc_report::RunSummary {
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "afc run failed: {stderr}");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("no JSON summary ({e}): {stderr}"))
}

/// The pid of a role process started for `cfg`, waiting up to 30 s for it to appear.
pub fn wait_for_pid(role: &str, cfg: &Path) -> i32 {
    let t = std::time::Instant::now();
    loop {
        if let Some(p) = pid_of(role, cfg) {
            return p;
        }
        assert!(t.elapsed() < std::time::Duration::from_secs(30), "no {role} process appeared");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}
