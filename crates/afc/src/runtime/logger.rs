//! `afc logger CONFIG`: subscribes to the deployment's services and writes an MCAP file with
//! JSON messages and JSON schemas (which Foxglove and PlotJuggler show), and optionally CSV.
//!
//! It can never block the loop: the services use safe overflow, so a logger that falls more
//! than its buffer (`ipc.logger_buffer` samples) behind loses its oldest samples rather than
//! stalling a publisher. Every lost sample is counted from the publication indexes each sample
//! carries (consecutive per publishing process; the cycle numbers may skip where the HAL
//! skipped overdue cycles or the controller skipped stale samples).

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::Duration;

use afc_config::Config;
use afc_ipc::{CommandSample, HalStatus, ServiceSettings, StateSample};
use afc_rt::signals;
use anyhow::{Context, Result};
use serde::Serialize;

use super::{RoleArgs, ready, write_report};

#[derive(Debug, Clone, clap::Args)]
pub struct LoggerArgs {
    #[command(flatten)]
    pub role: RoleArgs,
    /// The MCAP file's name inside the run directory [default: afc.mcap, or afc-N.mcap after
    /// a restart].
    #[arg(long)]
    pub file: Option<String>,
}

#[derive(Debug, Default, Serialize)]
pub struct TopicCount {
    pub logged: u64,
    pub lost: u64,
    pub first: Option<u64>,
    pub last: Option<u64>,
}

#[derive(Debug, Serialize)]
pub struct LoggerReport {
    pub pid: u32,
    pub log_path: String,
    pub samples_logged: u64,
    pub samples_lost: u64,
    pub state: TopicCount,
    pub command: TopicCount,
    pub hal_status: TopicCount,
}

/// Counts a topic's samples and the gaps in its sequence.
fn count(t: &mut TopicCount, seq: u64) {
    match t.last {
        // A smaller number is a new publisher (a restarted controller): no loss.
        Some(last) if seq > last + 1 => t.lost += seq - last - 1,
        _ => {}
    }
    t.first.get_or_insert(seq);
    t.last = Some(seq);
    t.logged += 1;
}

fn num(out: &mut String, key: &str, v: f64) {
    // JSON has no NaN or infinity.
    if v.is_finite() {
        let _ = write!(out, "\"{key}\":{v},");
    } else {
        let _ = write!(out, "\"{key}\":null,");
    }
}

fn close(mut s: String) -> String {
    if s.ends_with(',') {
        s.pop();
    }
    s.push('}');
    s
}

fn state_json(s: &StateSample) -> String {
    let mut o = format!(
        "{{\"seq\":{},\"index\":{},\"t_mono_ns\":{},\"hal_flags\":{},\"order\":{},",
        s.seq, s.index, s.t_mono_ns, s.hal_flags, s.order
    );
    let n = (s.order as usize).min(afc_ipc::MAX_STATE);
    o.push_str("\"x\":[");
    for (i, v) in s.x[..n].iter().enumerate() {
        if i > 0 {
            o.push(',');
        }
        if v.is_finite() {
            let _ = write!(o, "{v}");
        } else {
            o.push_str("null");
        }
    }
    o.push_str("],");
    for (i, v) in s.x[..n].iter().enumerate() {
        num(&mut o, &format!("x{i}"), *v);
    }
    close(o)
}

fn command_json(c: &CommandSample) -> String {
    let mut o =
        format!("{{\"seq\":{},\"index\":{},\"flags\":{},\"compute_ns\":{},", c.seq, c.index, c.flags, c.compute_ns);
    for (k, v) in [
        ("u", c.u),
        ("u_fcmac", c.u_fcmac),
        ("u_r", c.u_r),
        ("d_hat", c.d_hat),
        ("e", c.e),
        ("e_s", c.e_s),
        ("s1", c.s1),
        ("s2", c.s2),
        ("yd", c.yd),
        ("w_hat_norm", c.w_norm),
    ] {
        num(&mut o, k, v);
    }
    close(o)
}

fn status_json(s: &HalStatus) -> String {
    let mut o = format!(
        "{{\"seq\":{},\"index\":{},\"hal_flags\":{},\"command_seq\":{},\"misses_total\":{},\"consecutive_misses\":{},\"faults\":{},\"wakeup_ns\":{},\"ipc_ns\":{},",
        s.seq,
        s.index,
        s.hal_flags,
        s.command_seq,
        s.misses_total,
        s.consecutive_misses,
        s.faults,
        s.wakeup_ns,
        s.ipc_ns
    );
    num(&mut o, "applied_u", s.applied_u);
    close(o)
}

const STATE_SCHEMA: &str = r#"{"title":"afc.State","type":"object","properties":{"seq":{"type":"integer"},"t_mono_ns":{"type":"integer"},"hal_flags":{"type":"integer"},"order":{"type":"integer"},"x":{"type":"array","items":{"type":"number"}},"x0":{"type":"number"},"x1":{"type":"number"},"x2":{"type":"number"}}}"#;
const COMMAND_SCHEMA: &str = r#"{"title":"afc.Command","type":"object","properties":{"seq":{"type":"integer"},"index":{"type":"integer"},"flags":{"type":"integer"},"compute_ns":{"type":"integer"},"u":{"type":"number"},"u_fcmac":{"type":"number"},"u_r":{"type":"number"},"d_hat":{"type":"number"},"e":{"type":"number"},"e_s":{"type":"number"},"s1":{"type":"number"},"s2":{"type":"number"},"yd":{"type":"number"},"w_hat_norm":{"type":"number"}}}"#;
const STATUS_SCHEMA: &str = r#"{"title":"afc.HalStatus","type":"object","properties":{"seq":{"type":"integer"},"hal_flags":{"type":"integer"},"command_seq":{"type":"integer"},"misses_total":{"type":"integer"},"consecutive_misses":{"type":"integer"},"faults":{"type":"integer"},"wakeup_ns":{"type":"integer"},"ipc_ns":{"type":"integer"},"applied_u":{"type":"number"}}}"#;

fn realtime_offset_ns() -> u64 {
    let mono = afc_rt::clock::now_ns();
    let wall = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos() as u64;
    wall.saturating_sub(mono)
}

pub fn run(args: LoggerArgs) -> Result<()> {
    signals::install();
    let cfg = Config::load(&args.role.config)?;
    let rt = &cfg.runtime;
    let dir = &args.role.out;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let node = afc_ipc::node(&rt.deployment, "logger")?;
    let services = afc_ipc::open_services(&node, &rt.deployment, ServiceSettings { max_buffer: rt.logger_buffer })?;
    let state_sub =
        services.state.subscriber_builder().buffer_size(rt.logger_buffer).create().context("state subscriber")?;
    let cmd_sub =
        services.command.subscriber_builder().buffer_size(rt.logger_buffer).create().context("command subscriber")?;
    let status_sub =
        services.status.subscriber_builder().buffer_size(rt.logger_buffer).create().context("status subscriber")?;

    let name = args.file.clone().unwrap_or_else(|| "afc.mcap".into());
    let path: PathBuf = dir.join(&name);
    let mut mcap = if rt.mcap {
        let mut w = afc_mcap::Writer::create(&path, "", "afc logger", rt.chunk_messages)
            .with_context(|| format!("creating {}", path.display()))?;
        let s1 = w.add_schema("afc.State", "jsonschema", STATE_SCHEMA.as_bytes())?;
        let s2 = w.add_schema("afc.Command", "jsonschema", COMMAND_SCHEMA.as_bytes())?;
        let s3 = w.add_schema("afc.HalStatus", "jsonschema", STATUS_SCHEMA.as_bytes())?;
        let c1 = w.add_channel(s1, "/state", "json")?;
        let c2 = w.add_channel(s2, "/command", "json")?;
        let c3 = w.add_channel(s3, "/hal_status", "json")?;
        Some((w, [c1, c2, c3]))
    } else {
        None
    };
    let stem = name.trim_end_matches(".mcap").to_string();
    let mut csv = if rt.csv {
        let open = |topic: &str, header: &str| -> Result<BufWriter<File>> {
            let p = dir.join(format!("{stem}-{topic}.csv"));
            let mut f = BufWriter::new(File::create(&p).with_context(|| format!("creating {}", p.display()))?);
            writeln!(f, "{header}")?;
            Ok(f)
        };
        Some([
            open("state", "seq,t_mono_ns,hal_flags,x0,x1,x2")?,
            open("command", "seq,index,flags,u,u_fcmac,u_r,d_hat,e,e_s,s1,s2,yd,w_hat_norm,compute_ns")?,
            open(
                "hal_status",
                "seq,hal_flags,applied_u,command_seq,misses_total,consecutive_misses,faults,wakeup_ns,ipc_ns",
            )?,
        ])
    } else {
        None
    };

    let offset = realtime_offset_ns();
    let (mut st, mut cm, mut hs) = (TopicCount::default(), TopicCount::default(), TopicCount::default());
    ready("logger");
    let mut idle_after_stop = 0;
    loop {
        let mut any = false;
        while let Ok(Some(s)) = state_sub.receive() {
            any = true;
            count(&mut st, s.index);
            if let Some((w, ch)) = mcap.as_mut() {
                w.write(ch[0], s.seq as u32, offset + s.t_mono_ns, offset + s.t_mono_ns, state_json(&s).as_bytes())?;
            }
            if let Some(c) = csv.as_mut() {
                writeln!(c[0], "{},{},{},{},{},{}", s.seq, s.t_mono_ns, s.hal_flags, s.x[0], s.x[1], s.x[2])?;
            }
        }
        while let Ok(Some(c)) = cmd_sub.receive() {
            any = true;
            count(&mut cm, c.index);
            if let Some((w, ch)) = mcap.as_mut() {
                w.write(ch[1], c.seq as u32, offset + c.t_mono_ns, offset + c.t_mono_ns, command_json(&c).as_bytes())?;
            }
            if let Some(f) = csv.as_mut() {
                writeln!(
                    f[1],
                    "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                    c.seq,
                    c.index,
                    c.flags,
                    c.u,
                    c.u_fcmac,
                    c.u_r,
                    c.d_hat,
                    c.e,
                    c.e_s,
                    c.s1,
                    c.s2,
                    c.yd,
                    c.w_norm,
                    c.compute_ns
                )?;
            }
        }
        while let Ok(Some(s)) = status_sub.receive() {
            any = true;
            count(&mut hs, s.index);
            let t = offset + afc_rt::clock::now_ns();
            if let Some((w, ch)) = mcap.as_mut() {
                w.write(ch[2], s.seq as u32, t, t, status_json(&s).as_bytes())?;
            }
            if let Some(f) = csv.as_mut() {
                writeln!(
                    f[2],
                    "{},{},{},{},{},{},{},{},{}",
                    s.seq,
                    s.hal_flags,
                    s.applied_u,
                    s.command_seq,
                    s.misses_total,
                    s.consecutive_misses,
                    s.faults,
                    s.wakeup_ns,
                    s.ipc_ns
                )?;
            }
        }
        if signals::stop_requested() {
            // Drain what is still queued, then stop.
            if !any {
                idle_after_stop += 1;
                if idle_after_stop >= 3 {
                    break;
                }
            }
        } else if !any {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let logged = st.logged + cm.logged + hs.logged;
    if let Some((w, _)) = mcap {
        w.finish().with_context(|| format!("finishing {}", path.display()))?;
    }
    if let Some(files) = csv {
        for mut f in files {
            f.flush()?;
        }
    }
    let report = LoggerReport {
        pid: std::process::id(),
        log_path: path.display().to_string(),
        samples_logged: logged,
        samples_lost: st.lost + cm.lost + hs.lost,
        state: st,
        command: cm,
        hal_status: hs,
    };
    write_report(dir, &format!("logger-report-{stem}.json"), &report)?;
    Ok(())
}
