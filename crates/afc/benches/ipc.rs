//! `cargo bench -p afc --bench ipc`: the state-to-command round trip of the real pipeline
//! (`afc run --lockstep`: the HAL and the controller processes) against a bare iceoryx2
//! ping-pong of the same payloads between two processes, measured in the same run, with the
//! controller polling and blocking; and lockstep throughput through the three processes against
//! the in-process simulator. Prints Markdown tables for BENCHMARKS.md.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use afc_ipc::{CommandSample, ServiceSettings, StateSample};
use afc_rt::clock::now_ns;
use afc_rt::latency::{Latency, Stats};

const N: u64 = 20_000;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The pong side: answers each state with a command, polling or blocking on the state event.
fn pong(deployment: &str, blocking: bool) {
    afc_rt::setup::apply(&afc_rt::setup::RtRequest { fifo_priority: Some(79), cpu: None, lock_memory: true });
    let node = afc_ipc::node(deployment, "pong").unwrap();
    let s = afc_ipc::open_services(&node, deployment, ServiceSettings { max_buffer: 64 }).unwrap();
    let sub = s.state.subscriber_builder().buffer_size(16).create().unwrap();
    let publ = s.command.publisher_builder().create().unwrap();
    let listener = s.state_event.listener_builder().create().unwrap();
    println!("READY");
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        if blocking {
            let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        }
        while let Ok(Some(x)) = sub.receive() {
            if x.seq == u64::MAX {
                return;
            }
            let _ = publ.send_copy(CommandSample { seq: x.seq, ..CommandSample::default() });
        }
        if !blocking {
            std::hint::spin_loop();
        }
    }
}

fn ping(deployment: &str, blocking: bool) -> Stats {
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(exe)
        .env("AFC_BENCH_PONG", if blocking { "event" } else { "poll" })
        .env("AFC_BENCH_DEPLOYMENT", deployment)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.as_mut().unwrap()), &mut line).unwrap();
    afc_rt::setup::apply(&afc_rt::setup::RtRequest { fifo_priority: Some(80), cpu: None, lock_memory: true });
    let node = afc_ipc::node(deployment, "ping").unwrap();
    let s = afc_ipc::open_services(&node, deployment, ServiceSettings { max_buffer: 64 }).unwrap();
    let publ = s.state.publisher_builder().create().unwrap();
    let sub = s.command.subscriber_builder().buffer_size(16).create().unwrap();
    let notifier = s.state_event.notifier_builder().create().unwrap();
    while s.command.dynamic_config_publishers() == 0 {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut lat = Latency::new("rtt");
    for i in 0..N + 1000 {
        let t0 = now_ns();
        publ.send_copy(StateSample { seq: i, ..StateSample::default() }).unwrap();
        let _ = notifier.notify();
        'wait: loop {
            while let Ok(Some(c)) = sub.receive() {
                if c.seq == i {
                    break 'wait;
                }
            }
            std::hint::spin_loop();
        }
        if i >= 1000 {
            lat.record(now_ns() - t0);
        }
    }
    publ.send_copy(StateSample { seq: u64::MAX, ..StateSample::default() }).unwrap();
    let _ = notifier.notify();
    let _ = child.wait();
    drop((publ, sub, notifier, s, node));
    let _ = afc_ipc::remove_deployment_domain(deployment);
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

/// A lockstep run of `cycles` through the three processes: (round trip, cycles per second).
fn pipeline(wait: &str, cycles: u64) -> (Stats, f64) {
    let dir = std::env::temp_dir().join(format!("afc-bench-{wait}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(root().join("configs/ex1-pendulum-thm2.toml")).unwrap();
    let cfg = dir.join("config.toml");
    std::fs::write(
        &cfg,
        format!("{text}\n[deployment]\nname = \"bench-{wait}-{}\"\n[ipc]\nwait = \"{wait}\"\n", std::process::id()),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_afc"))
        .arg("run")
        .arg(&cfg)
        .args(["--lockstep", "--duration", &format!("{}", cycles as f64 * 0.001), "--out"])
        .arg(dir.join("run"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let hal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("run/hal-report.json")).unwrap()).unwrap();
    let rt: Stats = serde_json::from_value::<StatsDe>(hal["round_trip"].clone()).unwrap().into();
    let rate = hal["cycles"].as_f64().unwrap() / hal["summary"]["wall_s"].as_f64().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    (rt, rate)
}

#[derive(serde::Deserialize)]
struct StatsDe {
    count: u64,
    min_us: f64,
    avg_us: f64,
    p50_us: f64,
    p99_us: f64,
    p999_us: f64,
    p9999_us: f64,
    max_us: f64,
}

impl From<StatsDe> for Stats {
    fn from(s: StatsDe) -> Stats {
        Stats {
            count: s.count,
            min_us: s.min_us,
            avg_us: s.avg_us,
            p50_us: s.p50_us,
            p99_us: s.p99_us,
            p999_us: s.p999_us,
            p9999_us: s.p9999_us,
            max_us: s.max_us,
        }
    }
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

fn row(name: &str, s: &Stats) {
    println!("| {name} | {} | {:.2} | {:.2} | {:.2} | {:.2} |", s.count, s.p50_us, s.p99_us, s.p999_us, s.max_us);
}

fn main() {
    if let Ok(mode) = std::env::var("AFC_BENCH_PONG") {
        pong(&std::env::var("AFC_BENCH_DEPLOYMENT").unwrap(), mode == "event");
        return;
    }
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let pid = std::process::id();
    println!("| round trip (us) | count | p50 | p99 | p99.9 | max |");
    println!("|---|---:|---:|---:|---:|---:|");
    let mut ratios = Vec::new();
    for (mode, wait) in [("polling", "poll"), ("blocking", "event")] {
        let bare = ping(&format!("bench-pp-{wait}-{pid}"), wait == "event");
        let (real, _) = pipeline(wait, N);
        row(&format!("bare iceoryx2 ping-pong, {mode}"), &bare);
        row(&format!("HAL -> controller -> HAL (afc run --lockstep), {mode}"), &real);
        ratios.push((mode, real.p50_us / bare.p50_us, real.p99_us / bare.p99_us));
    }
    println!();
    for (mode, r50, r99) in ratios {
        println!("ratio pipeline / bare, {mode}: p50 {r50:.2}x, p99 {r99:.2}x");
    }
    let (_, lock_rate) = pipeline("poll", 60_000);
    let sim = sim_rate();
    println!();
    println!("| throughput | cycles per second |");
    println!("|---|---:|");
    println!("| afc run --lockstep (three processes, polling) | {lock_rate:.0} |");
    println!("| afc sim loop (one process) | {sim:.0} |");
    println!("ratio lockstep / in-process: {:.4}", lock_rate / sim);
}
