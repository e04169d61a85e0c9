//! `cargo bench -p afc --bench ipc`: how the HAL and the controller wait for each other, measured
//! side by side in one run. Prints Markdown tables for BENCHMARKS.md.
//!
//! 1. A bare iceoryx2 ping-pong of the same payloads between two processes, both sides polling or
//!    both blocking on events, on CPUs apart and on one shared CPU: the floor of each mode. The
//!    blocking ones are paced at 1 kHz like the loop (`AFC_BENCH_PERIOD_US`).
//! 2. The real pipeline (`afc run`, HAL, controller and logger processes) in real time at 1 kHz
//!    for `AFC_BENCH_SECONDS` (default 20) per placement: CPUs apart with the controller polling
//!    and the HAL spinning briefly, CPUs apart blocking, one shared CPU blocking (with the logger
//!    on another CPU, and on the loops' CPU too: `realtime.logger_cpu`). Per run: the
//!    round trip (state published to command received), the misses, and the CPU each loop's
//!    process used per cycle (from /proc, the same way for every binary).
//! 3. With `AFC_BENCH_BASELINE=/path/to/an/older/afc`, the same placements run with that binary too
//!    (its own defaults), so a change is judged against its baseline in the same run.
//! 4. On one shared CPU, alternating pairs: a bare blocking ping-pong of `AFC_BENCH_PAIR_SECONDS`
//!    (default 10) at 1 kHz, then the pipeline for as long, `AFC_BENCH_PAIRS` times (default 6).
//!    This VM's round trips drift by a third and more within minutes, so a single pair of runs
//!    puts the ratio anywhere in that range; each pair sees the same minute of the machine, and
//!    the median of the pairs' ratios is the figure.
//! 5. Lockstep throughput through the three processes against the in-process simulator.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use afc_ipc::{CommandSample, ServiceSettings, StateSample};
use afc_report::HalReport;
use afc_rt::clock::now_ns;
use afc_rt::latency::{Latency, Stats};

const N: u64 = 20_000;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn rt(prio: u8, cpu: Option<usize>) {
    afc_rt::setup::apply(&afc_rt::setup::RtRequest { fifo_priority: Some(prio), cpu, lock_memory: true });
}

/// Back to normal scheduling on every CPU: the `afc run` processes this bench starts would inherit
/// the ping side's SCHED_FIFO and CPU (and run their logger at FIFO 80 on the HAL's CPU).
fn normal() {
    // SAFETY: a zeroed sched_param is valid (priority 0, as SCHED_OTHER needs); the call affects
    // only this thread's policy.
    let param: libc::sched_param = unsafe { core::mem::zeroed() };
    // SAFETY: `param` is a valid sched_param for the duration of the call.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
    // SAFETY: a zeroed cpu_set_t is an empty set, filled with every CPU below; the size passed is
    // the set's own.
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for c in 0..libc::CPU_SETSIZE as usize {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set);
        libc::munlockall();
    }
}

/// The pong side: answers each state with a command, polling or blocking on the state event.
fn pong(deployment: &str, blocking: bool, cpu: Option<usize>) {
    rt(79, cpu);
    let node = afc_ipc::node(deployment, "pong").unwrap();
    let s = afc_ipc::open_services(&node, deployment, ServiceSettings { max_buffer: 64 }).unwrap();
    let sub = s.state.subscriber_builder().buffer_size(16).create().unwrap();
    let publ = s.command.publisher_builder().create().unwrap();
    let listener = s.state_event.listener_builder().create().unwrap();
    let notifier = s.command_event.notifier_builder().create().unwrap();
    println!("READY");
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        if blocking {
            afc_ipc::wait_event_until(&listener, now_ns() + 100_000_000);
        }
        while let Ok(Some(x)) = sub.receive() {
            if x.seq == u64::MAX {
                return;
            }
            let _ = publ.send_copy(CommandSample { seq: x.seq, ..CommandSample::default() });
            let _ = notifier.notify();
        }
        if blocking {
            afc_ipc::consume_events(&listener);
        }
        if !blocking {
            std::hint::spin_loop();
        }
    }
}

/// The period of the blocking round trips in us (`AFC_BENCH_PERIOD_US`, default 1000: paced like
/// the 1 kHz loop it is the baseline of, from an absolute clock, so each round trip starts from
/// the same cold caches and sleeping peer as the pipeline's).
fn period_us() -> u64 {
    std::env::var("AFC_BENCH_PERIOD_US").ok().and_then(|s| s.parse().ok()).unwrap_or(1000)
}

/// The ping side: `n` round trips (after 1000 not counted), polling or blocking for each answer.
fn ping(deployment: &str, blocking: bool, cpus: (usize, usize), n: u64) -> Stats {
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(exe)
        .env("AFC_BENCH_PONG", if blocking { "event" } else { "poll" })
        .env("AFC_BENCH_DEPLOYMENT", deployment)
        .env("AFC_BENCH_CPU", cpus.1.to_string())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.as_mut().unwrap()), &mut line).unwrap();
    rt(80, Some(cpus.0));
    let node = afc_ipc::node(deployment, "ping").unwrap();
    let s = afc_ipc::open_services(&node, deployment, ServiceSettings { max_buffer: 64 }).unwrap();
    let publ = s.state.publisher_builder().create().unwrap();
    let sub = s.command.subscriber_builder().buffer_size(16).create().unwrap();
    let notifier = s.state_event.notifier_builder().create().unwrap();
    let listener = s.command_event.listener_builder().create().unwrap();
    // `AFC_BENCH_EXTRA_SUB=1`: a second subscriber on each topic, as the pipeline's logger is.
    let _extra = std::env::var("AFC_BENCH_EXTRA_SUB").is_ok_and(|v| v == "1").then(|| {
        (
            s.state.subscriber_builder().buffer_size(64).create().unwrap(),
            s.command.subscriber_builder().buffer_size(afc_ipc::COMMAND_BUFFER).create().unwrap(),
        )
    });
    while s.command.dynamic_config_publishers() == 0 {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut lat = Latency::new("rtt");
    let clock = afc_rt::clock::LoopClock::starting_in(period_us() * 1000, 1_000_000);
    for i in 0..n + 1000 {
        if blocking {
            // Paced like the loop: the pong is asleep when the next state comes, so every round
            // trip pays both wake-ups.
            clock.wait(i);
        }
        publ.send_copy(StateSample { seq: i, ..StateSample::default() }).unwrap();
        let _ = notifier.notify();
        // From the notification sent to the answer received: the HAL's round trip the same.
        let t0 = now_ns();
        'wait: loop {
            while let Ok(Some(c)) = sub.receive() {
                if c.seq == i {
                    break 'wait;
                }
            }
            if blocking {
                afc_ipc::wait_event_until(&listener, now_ns() + 100_000_000);
            } else {
                std::hint::spin_loop();
            }
        }
        // Received: the HAL takes its `t_rx` here too, and consumes its events after the cycle.
        let t1 = now_ns();
        if blocking {
            afc_ipc::consume_events(&listener);
        }
        if i >= 1000 {
            lat.record(t1 - t0);
        }
    }
    publ.send_copy(StateSample { seq: u64::MAX, ..StateSample::default() }).unwrap();
    let _ = notifier.notify();
    let _ = child.wait();
    drop((publ, sub, notifier, listener, s, node));
    let _ = afc_ipc::remove_deployment_domain(deployment);
    normal();
    lat.stats()
}

trait Publishers {
    fn dynamic_config_publishers(&self) -> usize;
}

impl Publishers
    for afc_ipc::iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        afc_ipc::iceoryx2::service::ipc::Service,
        CommandSample,
        (),
    >
{
    fn dynamic_config_publishers(&self) -> usize {
        use afc_ipc::iceoryx2::service::port_factory::PortFactory as _;
        self.dynamic_config().number_of_publishers()
    }
}

/// Clock ticks of CPU (user + system) the process has used, from /proc/PID/stat.
fn proc_ticks(pid: i32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The fields after the command name, which is in parentheses and may hold spaces.
    let rest = &text[text.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// The pid of the `role` process of the run of `cfg`, from /proc.
fn pid_of(role: &str, cfg: &Path) -> Option<i32> {
    let needle = format!("\0{role}\0{}\0", cfg.display());
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid = e.file_name().to_str()?.parse::<i32>().ok()?;
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        format!("\0{}", String::from_utf8_lossy(&cmd)).contains(&needle).then_some(pid)
    })
}

/// One real-time run's figures.
#[derive(Debug, Clone, Copy)]
struct RunFigures {
    round_trip: Stats,
    cycles: u64,
    misses: u64,
    /// CPU per cycle of each loop's process, us.
    hal_cpu_us: f64,
    ctrl_cpu_us: f64,
}

/// A real-time run of `afc` (this build or a baseline) with `extra` TOML appended.
fn realtime(exe: &Path, tag: &str, extra: &str, seconds: f64) -> RunFigures {
    let dir = std::env::temp_dir().join(format!("afc-bench-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(root().join("configs/ex1-pendulum-thm2.toml")).unwrap();
    let cfg = dir.join("config.toml");
    let name = format!("bench-{tag}-{}", std::process::id());
    std::fs::write(&cfg, format!("{text}\n[deployment]\nname = \"{name}\"\n{extra}\n")).unwrap();
    let mut child = Command::new(exe)
        .arg("run")
        .arg(&cfg)
        .args(["--duration", &seconds.to_string(), "--out"])
        .arg(dir.join("run"))
        // The figures come from the reports; nothing is read from the pipes while it runs.
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // CPU of the two loop processes, sampled while they run: the last sample counts.
    let (mut hal, mut ctrl) = (None::<(i32, u64, Instant, u64, Instant)>, None::<(i32, u64, Instant, u64, Instant)>);
    while child.try_wait().unwrap().is_none() {
        for (role, slot) in [("hal", &mut hal), ("controller", &mut ctrl)] {
            match slot {
                None => {
                    if let Some(pid) = pid_of(role, &cfg)
                        && let Some(t) = proc_ticks(pid)
                    {
                        *slot = Some((pid, t, Instant::now(), t, Instant::now()));
                    }
                }
                Some((pid, _, _, last, at)) => {
                    if let Some(t) = proc_ticks(*pid) {
                        (*last, *at) = (t, Instant::now());
                    }
                }
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "afc run ({}) failed: {status}", exe.display());
    // Both baseline and current HAL reports have these keys.
    let hal_report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("run/hal-report.json")).unwrap()).unwrap();
    let round_trip: Stats = serde_json::from_value(hal_report["round_trip"].clone()).unwrap();
    let cycles = hal_report["cycles"].as_u64().unwrap();
    let misses = hal_report["deadline_misses"].as_u64().unwrap();
    let tick_us = 1e6 / 100.0; // USER_HZ = 100 on Linux
    let per_cycle = |s: Option<(i32, u64, Instant, u64, Instant)>| {
        s.map_or(f64::NAN, |(_, t0, i0, t1, i1)| {
            let cycles_seen = i1.duration_since(i0).as_secs_f64() * 1000.0;
            (t1 - t0) as f64 * tick_us / cycles_seen
        })
    };
    let _ = std::fs::remove_dir_all(&dir);
    RunFigures { round_trip, cycles, misses, hal_cpu_us: per_cycle(hal), ctrl_cpu_us: per_cycle(ctrl) }
}

/// A lockstep run of `cycles` through the three processes: (round trip, cycles per second).
fn lockstep(cycles: u64) -> (Stats, f64) {
    let dir = std::env::temp_dir().join(format!("afc-bench-lock-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(root().join("configs/ex1-pendulum-thm2.toml")).unwrap();
    let cfg = dir.join("config.toml");
    std::fs::write(&cfg, format!("{text}\n[deployment]\nname = \"bench-lock-{}\"\n", std::process::id())).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_afc"))
        .arg("run")
        .arg(&cfg)
        .args(["--lockstep", "--duration", &format!("{}", cycles as f64 * 0.001), "--out"])
        .arg(dir.join("run"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let hal: HalReport = afc_report::read(&dir.join("run/hal-report.json")).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    (hal.round_trip, hal.cycles as f64 / hal.loop_wall_s)
}

fn sim_rate() -> f64 {
    let cfg = afc_config::Config::load(root().join("configs/ex1-pendulum-thm2.toml")).unwrap();
    let mut sim = afc_sim::Simulation::new(&cfg);
    let t = Instant::now();
    let mut acc = 0.0;
    while !sim.done() {
        acc += sim.step().out.u;
    }
    std::hint::black_box(acc);
    cfg.run.steps as f64 / t.elapsed().as_secs_f64()
}

/// Section 4: alternating pairs of a bare blocking ping-pong and the pipeline on one CPU.
fn shared_pairs(me: &Path, last: usize) {
    let env = |k: &str, d: f64| std::env::var(k).ok().and_then(|s| s.parse::<f64>().ok()).unwrap_or(d);
    let pairs = env("AFC_BENCH_PAIRS", 6.0) as usize;
    let seconds = env("AFC_BENCH_PAIR_SECONDS", 10.0);
    if pairs == 0 {
        return;
    }
    // The default on one CPU: both blocking, the logger elsewhere.
    let shared = &placements(last)[2];
    println!();
    println!("One CPU, alternating pairs of {seconds} s each ({}):", shared.0);
    println!();
    println!("| pair | bare round trip p50 (us) | pipeline round trip p50 (us) | ratio | pipeline misses |");
    println!("|---:|---:|---:|---:|---:|");
    let mut ratios = Vec::new();
    for i in 0..pairs {
        let bare =
            ping(&format!("bench-pp-pair-{}-{i}", std::process::id()), true, (last, last), (seconds * 1000.0) as u64);
        let f = realtime(me, &format!("pair{i}"), &shared.1, seconds);
        if f.round_trip.count == 0 || bare.count == 0 {
            println!("| {} | {:.2} | no answer in time | - | {} |", i + 1, bare.p50_us, f.misses);
            continue;
        }
        let r = f.round_trip.p50_us / bare.p50_us;
        ratios.push(r);
        println!("| {} | {:.2} | {:.2} | {r:.2} | {} |", i + 1, bare.p50_us, f.round_trip.p50_us, f.misses);
    }
    ratios.sort_by(f64::total_cmp);
    match ratios.len() {
        0 => println!("no pair had a round trip to compare"),
        n => println!(
            "pairs' ratio of round trip p50 to the bare ping-pong's: median {:.2}, range {:.2}-{:.2} ({n} of {pairs} pairs)",
            if n % 2 == 1 { ratios[n / 2] } else { 0.5 * (ratios[n / 2 - 1] + ratios[n / 2]) },
            ratios[0],
            ratios[n - 1]
        ),
    }
}

fn row(name: &str, s: &Stats) {
    println!("| {name} | {} | {:.2} | {:.2} | {:.2} | {:.2} |", s.count, s.p50_us, s.p99_us, s.p999_us, s.max_us);
}

/// The placements of the real-time runs: (name, TOML for the current build).
fn placements(last: usize) -> Vec<(&'static str, String)> {
    let apart = format!("[realtime]\nhal_cpu = {last}\ncontroller_cpu = 0\n");
    let shared = format!("[realtime]\nhal_cpu = {last}\ncontroller_cpu = {last}\n");
    vec![
        (
            "CPUs apart, controller polling, HAL spin 50 us",
            format!("{apart}[ipc]\nwait = \"poll\"\npoll_lead = 0.00005\nhal_spin = 0.00005\n"),
        ),
        ("CPUs apart, both blocking", apart.clone()),
        ("one CPU, both blocking, logger elsewhere", shared.clone()),
        ("one CPU, both blocking, logger on it too", format!("{shared}logger_cpu = {last}\n")),
    ]
}

fn main() {
    if let Ok(mode) = std::env::var("AFC_BENCH_PONG") {
        let cpu = std::env::var("AFC_BENCH_CPU").ok().and_then(|c| c.parse().ok());
        pong(&std::env::var("AFC_BENCH_DEPLOYMENT").unwrap(), mode == "event", cpu);
        return;
    }
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    if std::env::var("AFC_BENCH_ONLY_PINGPONG").is_ok() {
        let last = std::thread::available_parallelism().map_or(1, |n| n.get()) - 1;
        let st = ping(&format!("bench-pp-only-{}", std::process::id()), true, (last, last), N);
        row("both blocking, one CPU", &st);
        return;
    }
    let pid = std::process::id();
    let last = std::thread::available_parallelism().map_or(1, |n| n.get()) - 1;
    let seconds: f64 = std::env::var("AFC_BENCH_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(20.0);
    println!("| bare iceoryx2 ping-pong, round trip (us) | count | p50 | p99 | p99.9 | max |");
    println!("|---|---:|---:|---:|---:|---:|");
    let bare_poll = ping(&format!("bench-pp-poll-{pid}"), false, (last, 0), N);
    row("both polling, CPUs apart", &bare_poll);
    let bare_block = ping(&format!("bench-pp-block-{pid}"), true, (last, 0), N);
    row("both blocking, CPUs apart", &bare_block);
    let bare_shared = ping(&format!("bench-pp-shared-{pid}"), true, (last, last), N);
    row("both blocking, one CPU", &bare_shared);

    let me = PathBuf::from(env!("CARGO_BIN_EXE_afc"));
    let baseline = std::env::var_os("AFC_BENCH_BASELINE").map(PathBuf::from);
    println!();
    println!("{seconds} s real-time runs at 1 kHz (configs/ex1-pendulum-thm2.toml):");
    println!();
    println!(
        "| binary | placement | round trip p50 (us) | p99 (us) | misses | cycles | HAL CPU per cycle (us) | controller CPU per cycle (us) |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    let mut current = Vec::new();
    for (i, (name, extra)) in placements(last).into_iter().enumerate() {
        // The baseline gets the loops' CPUs only (it knows no [ipc] keys nor realtime.logger_cpu).
        let pin: String = extra
            .split("[ipc]")
            .next()
            .unwrap_or("")
            .lines()
            .filter(|l| !l.starts_with("logger_cpu"))
            .map(|l| format!("{l}\n"))
            .collect();
        let mut runs = vec![("this build", realtime(&me, &format!("p{i}"), &extra, seconds))];
        if let Some(b) = &baseline {
            // The baseline with the same CPUs and its own waiting defaults.
            runs.push(("baseline", realtime(b, &format!("b{i}"), &pin, seconds)));
        }
        for (who, f) in &runs {
            // A run whose commands all came too late has no round trip to show: it says so.
            let rtt = if f.round_trip.count == 0 {
                "no answer in time | -".to_string()
            } else {
                format!("{:.2} | {:.2}", f.round_trip.p50_us, f.round_trip.p99_us)
            };
            println!(
                "| {who} | {name} | {rtt} | {} | {} | {:.1} | {:.1} |",
                f.misses, f.cycles, f.hal_cpu_us, f.ctrl_cpu_us
            );
        }
        current.push((name, runs));
    }
    println!();
    for (name, runs) in &current {
        let f = runs[0].1;
        let vs = if name.starts_with("one CPU") {
            &bare_shared
        } else if name.contains("polling") {
            &bare_poll
        } else {
            &bare_block
        };
        print!("{name}: round trip p50 {:.2}x the bare ping-pong of its mode", f.round_trip.p50_us / vs.p50_us);
        match runs.get(1) {
            Some((_, b)) if b.round_trip.count == 0 => print!(", the baseline answered no cycle in time"),
            Some((_, b)) => print!(", {:.2}x the baseline's", f.round_trip.p50_us / b.round_trip.p50_us),
            None => {}
        }
        println!();
    }
    shared_pairs(&me, last);
    let (_, lock_rate) = lockstep(60_000);
    let sim = sim_rate();
    println!();
    println!("| throughput | cycles per second |");
    println!("|---|---:|");
    println!("| afc run --lockstep (three processes) | {lock_rate:.0} |");
    println!("| afc sim loop (one process) | {sim:.0} |");
    println!("ratio lockstep / in-process: {:.4}", lock_rate / sim);
}
