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
    /// The first file of this logger.
    pub log_path: String,
    /// Every file it wrote, in order (more than one with rotation; rotated-out files excluded).
    pub log_files: Vec<String>,
    /// Whether it stopped writing because the file system ran short of space.
    pub disk_full: bool,
    /// Samples received but not written after that.
    pub not_written_disk_full: u64,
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

/// The MCAP files of a logger: rotation by size or time, a bounded number kept, and a stop
/// before the disk fills.
struct LogFiles {
    dir: PathBuf,
    stem: String,
    rotate_bytes: Option<u64>,
    rotate_after: Option<Duration>,
    keep: usize,
    chunk: usize,
    min_free: u64,
    writer: Option<afc_mcap::Writer>,
    channels: [u16; 3],
    opened: std::time::Instant,
    next_index: u32,
    files: Vec<PathBuf>,
    disk_full: bool,
    not_written: u64,
    since_check: u32,
}

/// Free bytes for unprivileged users on the file system of `dir`.
fn free_bytes(dir: &std::path::Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st: libc::statvfs = unsafe { core::mem::zeroed() };
    // Safety: a valid path and out-pointer.
    (unsafe { libc::statvfs(c.as_ptr(), &mut st) } == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

impl LogFiles {
    fn open(dir: &std::path::Path, stem: &str, rt: &afc_config::RuntimeConfig) -> Result<LogFiles> {
        let mut l = LogFiles {
            dir: dir.into(),
            stem: stem.into(),
            rotate_bytes: rt.rotate_bytes,
            rotate_after: rt.rotate_seconds.map(Duration::from_secs_f64),
            keep: rt.keep_files as usize,
            chunk: rt.chunk_messages,
            min_free: rt.min_free_bytes,
            writer: None,
            channels: [0; 3],
            opened: std::time::Instant::now(),
            next_index: 0,
            files: Vec::new(),
            disk_full: false,
            not_written: 0,
            since_check: 0,
        };
        l.check_disk();
        if !l.disk_full {
            l.next()?;
        }
        Ok(l)
    }

    fn rotating(&self) -> bool {
        self.rotate_bytes.is_some() || self.rotate_after.is_some()
    }

    /// Finishes the current file and starts the next one.
    fn next(&mut self) -> Result<()> {
        if let Some(w) = self.writer.take() {
            w.finish().context("finishing an MCAP file")?;
        }
        // Never overwrite a log: an earlier run's files keep their names, this one takes the
        // next free one.
        let path = loop {
            let name = match (self.rotating(), self.next_index) {
                (true, i) => format!("{}-{i:04}.mcap", self.stem),
                (false, 0) => format!("{}.mcap", self.stem),
                (false, i) => format!("{}.{i}.mcap", self.stem),
            };
            self.next_index += 1;
            let path = self.dir.join(name);
            if !path.exists() {
                break path;
            }
        };
        let mut w = afc_mcap::Writer::create(&path, "", "afc logger", self.chunk)
            .with_context(|| format!("creating {}", path.display()))?;
        let s1 = w.add_schema("afc.State", "jsonschema", STATE_SCHEMA.as_bytes())?;
        let s2 = w.add_schema("afc.Command", "jsonschema", COMMAND_SCHEMA.as_bytes())?;
        let s3 = w.add_schema("afc.HalStatus", "jsonschema", STATUS_SCHEMA.as_bytes())?;
        self.channels = [
            w.add_channel(s1, "/state", "json")?,
            w.add_channel(s2, "/command", "json")?,
            w.add_channel(s3, "/hal_status", "json")?,
        ];
        self.writer = Some(w);
        self.opened = std::time::Instant::now();
        self.files.push(path);
        // Keep only the newest `keep` files.
        while self.keep > 0 && self.files.len() > self.keep {
            let old = self.files.remove(0);
            let _ = std::fs::remove_file(&old);
        }
        Ok(())
    }

    fn check_disk(&mut self) {
        if let Some(free) = free_bytes(&self.dir)
            && free < self.min_free
            && !self.disk_full
        {
            self.disk_full = true;
            eprintln!(
                "afc logger: ERROR: only {free} bytes free in {} (logger.min_free_bytes = {}): logging STOPPED; the control loop is unaffected",
                self.dir.display(),
                self.min_free
            );
            if let Some(w) = self.writer.take() {
                let _ = w.finish();
            }
        }
    }

    fn write(&mut self, topic: usize, seq: u32, t: u64, data: &[u8]) -> Result<()> {
        self.since_check += 1;
        if self.since_check >= 1000 {
            self.since_check = 0;
            self.check_disk();
        }
        let Some(w) = self.writer.as_mut() else {
            self.not_written += 1;
            return Ok(());
        };
        w.write(self.channels[topic], seq, t, t, data)?;
        let due = self.rotate_bytes.is_some_and(|b| w.bytes_written() >= b)
            || self.rotate_after.is_some_and(|d| self.opened.elapsed() >= d);
        if due {
            self.next()?;
        }
        Ok(())
    }

    fn finish(mut self) -> Result<(Vec<PathBuf>, bool, u64)> {
        if let Some(w) = self.writer.take() {
            w.finish().context("finishing an MCAP file")?;
        }
        Ok((self.files, self.disk_full, self.not_written))
    }
}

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
    let stem = name.trim_end_matches(".mcap").to_string();
    let mut mcap = if rt.mcap { Some(LogFiles::open(dir, &stem, rt)?) } else { None };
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
    super::sd_notify("READY=1");
    let mut idle_after_stop = 0;
    loop {
        let mut any = false;
        while let Ok(Some(s)) = state_sub.receive() {
            any = true;
            count(&mut st, s.index);
            if let Some(m) = mcap.as_mut() {
                m.write(0, s.seq as u32, offset + s.t_mono_ns, state_json(&s).as_bytes())?;
            }
            if let Some(c) = csv.as_mut() {
                writeln!(c[0], "{},{},{},{},{},{}", s.seq, s.t_mono_ns, s.hal_flags, s.x[0], s.x[1], s.x[2])?;
            }
        }
        while let Ok(Some(c)) = cmd_sub.receive() {
            any = true;
            count(&mut cm, c.index);
            if let Some(m) = mcap.as_mut() {
                m.write(1, c.seq as u32, offset + c.t_mono_ns, command_json(&c).as_bytes())?;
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
            if let Some(m) = mcap.as_mut() {
                m.write(2, s.seq as u32, t, status_json(&s).as_bytes())?;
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
    let (files, disk_full, not_written) = match mcap {
        Some(m) => m.finish()?,
        None => (Vec::new(), false, 0),
    };
    if let Some(files) = csv {
        for mut f in files {
            f.flush()?;
        }
    }
    let report = LoggerReport {
        pid: std::process::id(),
        log_path: files.first().map(|p| p.display().to_string()).unwrap_or_default(),
        log_files: files.iter().map(|p| p.display().to_string()).collect(),
        disk_full,
        not_written_disk_full: not_written,
        samples_logged: logged,
        samples_lost: st.lost + cm.lost + hs.lost,
        state: st,
        command: cm,
        hal_status: hs,
    };
    write_report(dir, &format!("logger-report-{stem}.json"), &report)?;
    Ok(())
}
