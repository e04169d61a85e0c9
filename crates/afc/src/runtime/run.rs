//! `afc run CONFIG`: starts the logger, the controller and the HAL as child processes (in that
//! order, each once the previous one is ready), supervises them with a restart policy per role
//! (like systemd's Restart=), stops them cleanly on SIGINT/SIGTERM or when the HAL has run its
//! cycles, and prints the summary. The tracking figures come from the HAL's own record (it sees
//! every command it applies), never from the logger, which may drop samples by design.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use afc_config::{Config, Restart};
use afc_rt::signals;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use serde_json::Value;

#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    pub config: PathBuf,
    /// Run for this many seconds of sample time [default: the config's run.duration].
    #[arg(long)]
    pub duration: Option<f64>,
    /// Lockstep: the HAL waits for each command instead of a wall-clock period.
    #[arg(long)]
    pub lockstep: bool,
    /// Run directory [default: out/run-DEPLOYMENT].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Timing audits: interleave blocks of N periods of the machine's floor with the pipeline
    /// (passed to the HAL).
    #[arg(long, default_value_t = 0, hide = true)]
    pub floor_block: u64,
    /// Test only: passed to the controller (see `afc controller --help`).
    #[arg(long, hide = true)]
    pub inject_stall: Option<String>,
    /// CAN backend: never enable the drive's power stage (passed to the HAL; timing audits).
    #[arg(long)]
    pub no_energise: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Logger,
    Controller,
    Hal,
    /// The virtual CAN servo, when the config asks for it (`vdrive.spawn`).
    VDrive,
}

impl Role {
    fn name(self) -> &'static str {
        match self {
            Role::Logger => "logger",
            Role::Controller => "controller",
            Role::Hal => "hal",
            Role::VDrive => "vdrive",
        }
    }
}

struct Proc {
    role: Role,
    child: Child,
    pids: Vec<u32>,
    restarts: u32,
    exits: Vec<String>,
    running: bool,
}

struct Launcher {
    exe: PathBuf,
    config: PathBuf,
    out: PathBuf,
    lockstep: bool,
    cycles: u64,
    ready_timeout: Duration,
    floor_block: u64,
    inject_stall: Option<String>,
    no_energise: bool,
}

impl Launcher {
    fn spawn(&self, role: Role, attempt: u32) -> Result<Child> {
        let mut cmd = Command::new(&self.exe);
        cmd.arg(role.name()).arg(&self.config).arg("--out").arg(&self.out);
        if self.lockstep && role != Role::VDrive {
            cmd.arg("--lockstep");
        }
        match role {
            Role::Hal => {
                cmd.arg("--cycles").arg(self.cycles.to_string());
                if self.floor_block > 0 {
                    cmd.arg("--floor-block").arg(self.floor_block.to_string());
                }
                if self.no_energise {
                    cmd.arg("--no-energise");
                }
            }
            Role::Controller => {
                if let Some(s) = &self.inject_stall {
                    cmd.arg("--inject-stall").arg(s);
                }
            }
            Role::Logger if attempt > 0 => {
                cmd.arg("--file").arg(format!("afc-{attempt}.mcap"));
            }
            Role::Logger | Role::VDrive => {}
        }
        cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::inherit());
        let mut child = cmd.spawn().with_context(|| format!("starting the {} process", role.name()))?;
        let stdout = child.stdout.take().expect("piped");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.starts_with("READY ") {
                    let _ = tx.send(());
                } else {
                    println!("{line}");
                }
            }
        });
        let deadline = Instant::now() + self.ready_timeout;
        loop {
            if rx.recv_timeout(Duration::from_millis(20)).is_ok() {
                return Ok(child);
            }
            if let Some(status) = child.try_wait()? {
                bail!("the {} process exited before it was ready ({})", role.name(), describe(status));
            }
            if Instant::now() > deadline || signals::stop_requested() {
                let _ = child.kill();
                let _ = child.wait();
                bail!("the {} process was not ready within {:?}", role.name(), self.ready_timeout);
            }
        }
    }
}

fn describe(s: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        _ => "unknown".into(),
    }
}

fn failed(s: ExitStatus) -> bool {
    !s.success()
}

fn terminate(p: &mut Proc) {
    if !p.running {
        return;
    }
    // Safety: signalling our own child.
    unsafe { libc::kill(p.child.id() as i32, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match p.child.try_wait() {
            Ok(Some(s)) => {
                p.exits.push(describe(s));
                break;
            }
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
            _ => {
                let _ = p.child.kill();
                if let Ok(s) = p.child.wait() {
                    p.exits.push(format!("{} (after SIGKILL)", describe(s)));
                }
                break;
            }
        }
    }
    p.running = false;
}

#[derive(Debug, Serialize)]
struct RoleSummary {
    pids: Vec<u32>,
    restarts: u32,
    exits: Vec<String>,
}

pub fn run(args: RunArgs) -> Result<()> {
    signals::install();
    // A broken config fails here, before any process starts.
    let cfg = Config::load(&args.config)?;
    let rt = cfg.runtime.clone();
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("out").join(format!("run-{}", rt.deployment)));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    for e in std::fs::read_dir(&out)?.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if n.ends_with("-report.json") || n.starts_with("controller-report") || n.starts_with("logger-report") {
            let _ = std::fs::remove_file(e.path());
        }
    }
    afc_ipc::clean_dead_nodes(&rt.deployment)?;
    let (alive, _) = afc_ipc::list_nodes(&rt.deployment)?;
    if !alive.is_empty() {
        bail!(
            "deployment `{}` is already running (nodes {alive:?}); stop it or choose another deployment.name",
            rt.deployment
        );
    }
    let cycles = match args.duration {
        Some(d) if d > 0.0 => (d / cfg.run.sample_period).round() as u64,
        Some(d) => bail!("--duration must be > 0, got {d}"),
        None => cfg.run.steps,
    };
    let launcher = Launcher {
        exe: std::env::current_exe().context("locating the afc executable")?,
        config: args.config.clone(),
        out: out.clone(),
        lockstep: args.lockstep,
        cycles,
        ready_timeout: Duration::from_secs_f64(rt.ready_timeout),
        floor_block: args.floor_block,
        inject_stall: args.inject_stall.clone(),
        no_energise: args.no_energise,
    };
    if let Some(s) = &args.inject_stall {
        super::controller::parse_stall(s)?;
    }

    // The virtual drive first: the HAL boots it when it starts.
    let mut vdrive = if rt.hal_backend == "can" && rt.can.vdrive_spawn {
        let _ = std::fs::remove_file(out.join("vdrive-report.json"));
        let child = launcher.spawn(Role::VDrive, 0)?;
        Some(Proc { role: Role::VDrive, pids: vec![child.id()], child, restarts: 0, exits: vec![], running: true })
    } else {
        None
    };
    let mut procs: Vec<Proc> = Vec::new();
    let started = (|| -> Result<()> {
        for role in [Role::Logger, Role::Controller, Role::Hal] {
            let child = launcher.spawn(role, 0)?;
            procs.push(Proc { role, pids: vec![child.id()], child, restarts: 0, exits: vec![], running: true });
        }
        Ok(())
    })();
    if let Err(e) = started {
        for p in procs.iter_mut().rev().chain(vdrive.as_mut()) {
            terminate(p);
        }
        let _ = afc_ipc::remove_deployment_domain(&rt.deployment);
        return Err(e);
    }

    // Least privilege: the deployment's segments must be this user's alone.
    let exposed = afc_ipc::shm_not_private(&rt.deployment);
    if !exposed.is_empty() {
        eprintln!(
            "afc run: WARNING: shared-memory files of deployment `{}` are open to other users: {exposed:?}",
            rt.deployment
        );
    }
    let policy = |r: Role| match r {
        Role::Hal => rt.restart_hal,
        Role::Controller => rt.restart_controller,
        Role::Logger => rt.restart_logger,
        Role::VDrive => Restart::Never,
    };
    let mut stop_sent = false;
    let hal_status = loop {
        std::thread::sleep(Duration::from_millis(5));
        if signals::stop_requested() && !stop_sent {
            // The HAL stops its loop, makes its safe stop and writes its report.
            unsafe { libc::kill(procs[2].child.id() as i32, libc::SIGTERM) };
            stop_sent = true;
        }
        if let Some(s) = procs[2].child.try_wait()? {
            procs[2].exits.push(describe(s));
            procs[2].running = false;
            break s;
        }
        for i in 0..2 {
            let p = &mut procs[i];
            if !p.running {
                continue;
            }
            let Some(s) = p.child.try_wait()? else { continue };
            p.exits.push(describe(s));
            p.running = false;
            eprintln!("afc run: the {} process (pid {}) stopped: {}", p.role.name(), p.child.id(), describe(s));
            let again = match policy(p.role) {
                Restart::Always => true,
                Restart::OnFailure => failed(s),
                Restart::Never => false,
            };
            if again && p.restarts < rt.max_restarts && !signals::stop_requested() {
                std::thread::sleep(Duration::from_secs_f64(rt.restart_delay));
                // The dead node's resources go first, so the new one opens clean services.
                let _ = afc_ipc::clean_dead_nodes(&rt.deployment);
                match launcher.spawn(p.role, p.restarts + 1) {
                    Ok(child) => {
                        p.restarts += 1;
                        p.pids.push(child.id());
                        eprintln!("afc run: restarted the {} process (pid {})", p.role.name(), child.id());
                        p.child = child;
                        p.running = true;
                    }
                    Err(e) => eprintln!("afc run: could not restart the {}: {e:#}", p.role.name()),
                }
            }
        }
    };
    // The HAL is done: stop the controller, then the logger (which drains its queues first).
    terminate(&mut procs[1]);
    terminate(&mut procs[0]);
    if let Some(v) = vdrive.as_mut() {
        terminate(v);
    }
    procs.extend(vdrive);
    let _ = afc_ipc::clean_dead_nodes(&rt.deployment);
    let domain_removed = afc_ipc::remove_deployment_domain(&rt.deployment).unwrap_or(false);
    let shm_left = afc_ipc::shm_files(&rt.deployment);

    let mut summary = collect(&out, &procs, &rt.deployment, args.lockstep, domain_removed, shm_left)?;
    summary["shm_private"] = exposed.is_empty().into();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_human(&summary);
    }
    if !hal_status.success() {
        bail!("the HAL process failed ({})", describe(hal_status));
    }
    Ok(())
}

fn read_json(p: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok()
}

fn collect(
    out: &Path,
    procs: &[Proc],
    deployment: &str,
    lockstep: bool,
    domain_removed: bool,
    shm_left: Vec<String>,
) -> Result<Value> {
    let hal = read_json(&out.join("hal-report.json")).context("the HAL wrote no report (hal-report.json)")?;
    let mut loggers = Vec::new();
    let mut controllers = Vec::new();
    for e in std::fs::read_dir(out)?.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if n.starts_with("logger-report") {
            loggers.extend(read_json(&e.path()));
        } else if n.starts_with("controller-report") {
            controllers.extend(read_json(&e.path()));
        }
    }
    let sum = |key: &str| loggers.iter().filter_map(|l| l[key].as_u64()).sum::<u64>();
    let logs: Vec<Value> =
        loggers.iter().flat_map(|l| l["log_files"].as_array().cloned().unwrap_or_default()).collect();
    let mut v = serde_json::Map::new();
    v.insert("deployment".into(), deployment.into());
    v.insert("lockstep".into(), lockstep.into());
    v.insert("out_dir".into(), out.display().to_string().into());
    if let Some(s) = hal["summary"].as_object() {
        for (k, x) in s {
            v.insert(k.clone(), x.clone());
        }
    }
    for k in ["cycles", "deadline_misses", "miss_runs", "faults", "commands_applied", "sched_policy", "sched_priority"]
    {
        v.insert(k.into(), hal[k].clone());
    }
    v.insert(
        "latency_us".into(),
        serde_json::json!({
            "wakeup": hal["wakeup"],
            "ipc": hal["ipc"],
            "compute": hal["compute"],
            "round_trip": hal["round_trip"],
            "state_to_controller": hal["state_to_controller"],
            "command_back": hal["command_back"],
            "end_to_end": hal["end_to_end"],
        }),
    );
    v.insert("latency_log".into(), hal["latency_log"].clone());
    v.insert("samples_logged".into(), sum("samples_logged").into());
    v.insert("samples_lost".into(), sum("samples_lost").into());
    v.insert("log_path".into(), logs.first().cloned().unwrap_or(Value::Null));
    v.insert("log_paths".into(), logs.into());
    v.insert("log_disk_full".into(), loggers.iter().any(|l| l["disk_full"] == true).into());
    let rt_alloc = hal["rt_allocations"].as_u64().unwrap_or(0)
        + controllers.iter().filter_map(|c| c["rt_allocations"].as_u64()).sum::<u64>();
    v.insert("rt_allocations".into(), rt_alloc.into());
    let mut roles = serde_json::Map::new();
    for p in procs {
        roles.insert(
            p.role.name().into(),
            serde_json::to_value(RoleSummary { pids: p.pids.clone(), restarts: p.restarts, exits: p.exits.clone() })?,
        );
    }
    v.insert("processes".into(), roles.into());
    v.insert("controllers".into(), controllers.into());
    if !hal["can"].is_null() {
        v.insert("can".into(), hal["can"].clone());
    }
    if let Some(d) = read_json(&out.join("vdrive-report.json")) {
        v.insert("vdrive".into(), d);
    }
    v.insert("domain_removed".into(), domain_removed.into());
    v.insert("shm_left".into(), shm_left.into());
    Ok(Value::Object(v))
}

fn print_human(s: &Value) {
    let f = |k: &str| s[k].as_f64().unwrap_or(f64::NAN);
    println!(
        "afc run: deployment {}, {} cycles{}",
        s["deployment"].as_str().unwrap_or("?"),
        s["cycles"],
        if s["lockstep"] == true { " (lockstep)" } else { "" }
    );
    println!(
        "  max |e| after transient {:.6}, tail {:.6}, final {:.6}",
        f("max_abs_e_after_transient"),
        f("max_abs_e_tail"),
        f("final_abs_e")
    );
    println!("  max |u| {:.4}, chattering {:.3} /s", f("max_abs_u"), f("chattering_tv_per_s"));
    println!("  deadline misses {}, faults {}", s["deadline_misses"], s["faults"].as_array().map_or(0, |a| a.len()));
    for m in ["wakeup", "ipc", "compute", "end_to_end"] {
        let l = &s["latency_us"][m];
        println!(
            "  {m:<10} p50 {:>8.2} us  p99 {:>8.2} us  p99.9 {:>8.2} us  max {:>8.2} us  (n = {})",
            l["p50_us"].as_f64().unwrap_or(0.0),
            l["p99_us"].as_f64().unwrap_or(0.0),
            l["p999_us"].as_f64().unwrap_or(0.0),
            l["max_us"].as_f64().unwrap_or(0.0),
            l["count"]
        );
    }
    println!("  samples logged {}, lost {}, log {}", s["samples_logged"], s["samples_lost"], s["log_path"]);
    let can = &s["can"];
    if !can.is_null() {
        let c = &can["counters"];
        println!(
            "  CAN node {} on {}: drive {}, first fault {}, SYNCs {}, TPDO cycles missing {}, rejected frames {} (length) {} (duplicate), EMCY {}, error frames {}, ENOBUFS {}",
            can["node_id"],
            can["iface"].as_str().unwrap_or("?"),
            can["drive_state"].as_str().unwrap_or("?"),
            if can["first_fault"].is_null() { "none".to_string() } else { can["first_fault"].to_string() },
            c["syncs_sent"],
            c["tpdo_missing_cycles"],
            c["rejected_length"],
            c["rejected_duplicate"],
            c["emcy_received"],
            c["error_frames"],
            c["tx_enobufs"]
        );
    }
}
