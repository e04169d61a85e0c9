//! On a real (virtual) CAN bus: the kernel filters of the master's socket and an SDO exchange
//! between two sockets on vcan0. Run where vcan0 exists, or through `tools/vcan-run`, which boots a
//! guest with CAN where this kernel has none. Elsewhere they fail, saying how to get vcan0.

use std::time::{Duration, Instant};

use hal_can::bus::{Bus, Received};
use hal_can::{Sdo, Tpdo1, cob};

mod common;
use common::{DriveThread, need_vcan0, python, settings};

fn drain(bus: &Bus) -> Vec<Received> {
    let mut v = Vec::new();
    while let Ok(Some(f)) = bus.recv(Duration::from_millis(300)) {
        v.push(f);
    }
    v
}

#[test]
fn kernel_filters_pass_only_the_nodes_own_answers() {
    need_vcan0();
    let node = 5u8;
    let master = Bus::open_master("vcan0", node).unwrap();
    let peer = Bus::open_all("vcan0").unwrap();
    // A flood of unrelated traffic: other nodes' PDOs and SDOs, other ids, our own requests.
    let mut sent_foreign = 0;
    for i in 0..500u32 {
        for id in
            [0x123, cob::TPDO1 + 6, cob::SDO_TX + 4, 0x7FF, cob::RPDO1 + node as u32, cob::SDO_RX + node as u32, 0x081]
        {
            peer.send(id, &i.to_le_bytes()).unwrap();
            sent_foreign += 1;
        }
    }
    // SYNC passes: the master times its cycle's answers from its own SYNC's echo.
    peer.send(cob::SYNC, &[]).unwrap();
    let tpdo = Tpdo1 { statusword: 0x0237, position: 4242, torque: -7 };
    peer.send(cob::TPDO1 + node as u32, &tpdo.encode()).unwrap();
    let got = drain(&master);
    assert!(sent_foreign > 3000);
    assert_eq!(got.len(), 2, "frames through the filter: {got:?}");
    assert_eq!(got[0], Received::Data { id: cob::SYNC, len: 0, data: [0; 8] });
    match got[1] {
        Received::Data { id, len, data } => {
            assert_eq!(id, cob::TPDO1 + node as u32);
            assert_eq!(Tpdo1::decode(&data[..len]), Ok(tpdo));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn an_sdo_upload_is_answered_across_the_bus() {
    need_vcan0();
    let node = 9u8;
    let master = Bus::open_master("vcan0", node).unwrap();
    let server = Bus::open_all("vcan0").unwrap();
    master.send(cob::SDO_RX + node as u32, &Sdo::Upload { index: 0x6061, sub: 0 }.encode()).unwrap();
    // The server side: read the request, answer with mode display 10 (cyclic synchronous torque).
    let t = Instant::now();
    let req = loop {
        if let Some(Received::Data { id, len, data }) = server.recv(Duration::from_millis(200)).unwrap()
            && id == cob::SDO_RX + node as u32
        {
            break Sdo::decode(&data[..len], true).unwrap();
        }
        assert!(
            t.elapsed() < common::budget(Duration::from_secs(10)),
            "no request ({})",
            can_testkit::this_test().describe()
        );
    };
    assert_eq!(req, Sdo::Upload { index: 0x6061, sub: 0 });
    server
        .send(cob::SDO_TX + node as u32, &Sdo::UploadOk { index: 0x6061, sub: 0, value: 10, len: 1 }.encode())
        .unwrap();
    let answer = loop {
        if let Some(Received::Data { id, len, data }) = master.recv(Duration::from_millis(200)).unwrap()
            && id == cob::SDO_TX + node as u32
        {
            break Sdo::decode(&data[..len], false).unwrap();
        }
        assert!(
            t.elapsed() < common::budget(Duration::from_secs(10)),
            "no answer ({})",
            can_testkit::this_test().describe()
        );
    };
    assert_eq!(answer, Sdo::UploadOk { index: 0x6061, sub: 0, value: 10, len: 1 });
}

// ---- The master against the virtual drive (in-process threads, a real vcan bus) ----

use std::sync::atomic::{AtomicU8, Ordering};

use afc_hal::{Hal, Lifecycle, Measurement};
use hal_can::master::CanHal;

/// Node ids handed out to the drives of this test binary (every test gets fresh ones).
static NEXT_NODE: AtomicU8 = AtomicU8::new(20);

#[test]
fn the_master_passes_the_hal_conformance_suite_against_the_virtual_drive() {
    need_vcan0();
    let mut drives = Vec::new();
    let make = || {
        let node = NEXT_NODE.fetch_add(1, Ordering::Relaxed);
        drives.push(DriveThread::start(node));
        // The suite activates two HALs one after the other and then reads the first: the first
        // drive's watchdogs must outlast the second's activation, which the emulated guest can
        // stretch past 500 ms when its host is busy (the watchdogs have their own tests).
        let mut s = settings(node, true);
        s.can.rpdo_deadline_ms = 10_000;
        s.can.consumer_timeout_ms = 10_000;
        CanHal::open(s).unwrap()
    };
    afc_hal::conformance::run_all(
        make,
        afc_hal::conformance::Expectations { valid_command: 0.2, out_of_limit_command: Some(1.6) },
    );
}

#[test]
fn a_panic_with_the_drive_enabled_still_stops_it() {
    need_vcan0();
    let node = NEXT_NODE.fetch_add(1, Ordering::Relaxed);
    // Watchdogs far longer than a panic's unwinding (a backtrace under emulation takes a second
    // or more), so that the stop can only have come from Drop.
    let drive = DriveThread::start(node);
    let r = std::panic::catch_unwind(|| {
        // As the HAL process does: the backtrace (resolved slowly under emulation, longer than
        // the drive's watchdogs when the guest is busy) waits until the drop has stopped the drive.
        let _stop_first = afc_rt::panic_stop::StopFirst::new();
        let mut s = settings(node, true);
        s.can.consumer_timeout_ms = 30_000;
        s.can.rpdo_deadline_ms = 30_000;
        let mut hal = CanHal::open(s).unwrap();
        hal.activate().unwrap();
        let mut m = Measurement::default();
        for k in 0..50 {
            hal.read(k, &mut m).unwrap();
            hal.write(k, 0.5).unwrap();
        }
        assert!(m.x[1] > 0.0, "a positive torque turns the axis forward: {m:?}");
        assert_eq!(hal.lifecycle(), Lifecycle::Active);
        panic!("a bug in the loop");
    });
    assert!(r.is_err());
    let report = drive.finish();
    assert_eq!(report.quick_stops, 1, "the drop ran quick stop: {report:?}");
    assert_eq!(report.final_state, "SwitchOnDisabled", "then disable voltage: {report:?}");
    assert!(report.faults.is_empty(), "a clean stop, not a watchdog fault: {report:?}");
}

#[test]
fn the_master_drives_a_servo_emulated_by_python_canopen() {
    need_vcan0();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let report_path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("canopen-drive.json");
    let _ = std::fs::remove_file(&report_path);
    let node = 7u8;
    let python = python();
    let mut peer = match std::process::Command::new(&python)
        .arg(root.join("tools/canopen-drive"))
        .args(["--iface", "vcan0", "--node", "7", "--rated-torque", "100", "--gear", "10", "--report"])
        .arg(&report_path)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
    {
        Ok(c) => c,
        Err(e) => panic!("{}: {e} (AFC_PYTHON names the Python to use; tools/test sets it)", python.display()),
    };
    let mut line = String::new();
    use std::io::BufRead;
    std::io::BufReader::new(peer.stdout.take().unwrap()).read_line(&mut line).unwrap();
    if !line.starts_with("READY") {
        let out = peer.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        panic!(
            "the python-canopen drive did not start with {}: {err}\n(tools/test installs the pinned \
             packages of tools/python-requirements.txt into a virtual environment and points AFC_PYTHON at it)",
            python.display()
        );
    }
    let mut s = settings(node, true);
    // The Python peer answers SYNC in milliseconds natively, tens of them under emulation.
    s.lockstep_wait = Duration::from_millis(500);
    s.can.sync_id = 0x080;
    let mut hal = CanHal::open(s).unwrap();
    hal.activate().unwrap_or_else(|e| panic!("against python-canopen: {e}"));
    let mut m = Measurement::default();
    let mut positions = Vec::new();
    for k in 0..40 {
        hal.read(k, &mut m).unwrap();
        positions.push(m.x[0]);
        hal.write(k, 0.5).unwrap();
    }
    hal.deactivate().unwrap();
    let counters = *hal.counters();
    drop(hal);
    // SAFETY: kill(2) on our own, not yet reaped child; it touches no memory of ours.
    unsafe { libc::kill(peer.id() as i32, libc::SIGTERM) };
    let out = peer.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    let e = &r["entries"];
    // What our master configured, as the third-party stack stored it.
    assert_eq!(e["6060:0"], 10, "mode: cyclic synchronous torque");
    assert_eq!(e["1006:0"], 10_000, "cycle period in us");
    // The heartbeat consumer: our node id and timeout at activation, cleared by the clean exit.
    let consumer: Vec<u64> = r["writes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w[0] == 0x1016 && w[1] == 1)
        .map(|w| w[2].as_u64().unwrap())
        .collect();
    // The settings' consumer time (stretched by the test's speed, as every budget here).
    let time = u64::from(common::can_settings(node).consumer_timeout_ms);
    assert_eq!(consumer, vec![(127 << 16) | time, 0], "0x1016:1 writes");
    assert_eq!(e["1017:0"], 50);
    assert_eq!(e["1600"], serde_json::json!([0x6040_0010u32, 0x6071_0010u32]));
    assert_eq!(e["1A00"], serde_json::json!([0x6041_0010u32, 0x6064_0020u32, 0x6077_0010u32]));
    assert_eq!(e["1A01"], serde_json::json!([0x606C_0020u32, 0x6061_0008u32]));
    assert_eq!(e["1400:1"], 0x200 + node as u32, "RPDO1 enabled on its COB-ID");
    assert_eq!(e["1800:2"], 1, "TPDO1 every SYNC");
    // The walk up, then the stop: quick stop, disable voltage.
    let cws: Vec<u64> = r["controlwords"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert_eq!(cws, vec![0x06, 0x07, 0x0F, 0x02, 0x00], "controlwords the peer saw");
    assert_eq!(r["final_state"], "switch_on_disabled");
    // 0.5 N m at the output = 0.05 N m at the motor = 500 per mille of 100 mN m.
    assert!(r["torques"].as_array().unwrap().iter().all(|t| t == 0 || t == 500), "{}", r["torques"]);
    assert!(r["torques"].as_array().unwrap().iter().filter(|t| **t == 500).count() >= 35);
    // And the peer's TPDOs decode to a motion our torque explains: monotonic forward.
    assert!(positions.windows(2).all(|w| w[1] >= w[0]), "{positions:?}");
    assert!(positions[39] > 0.0, "{positions:?}");
    assert_eq!(counters.rejected_length + counters.rejected_duplicate, 0, "{counters:?}");
}

fn sh(cmd: &str) -> bool {
    std::process::Command::new("sh").args(["-c", cmd]).status().is_ok_and(|s| s.success())
}

#[test]
fn a_full_transmit_queue_is_counted_and_not_fatal() {
    need_vcan0();
    // A second bus whose transmit queue we can fill: vcan1 behind a token bucket that drops what
    // exceeds it, so the master's sends fail with ENOBUFS as on a saturated real controller.
    let _ = sh("ip link del vcan1 2>/dev/null");
    assert!(sh("ip link add dev vcan1 type vcan && ip link set up vcan1"), "creating vcan1 (root, vcan module)");
    let node = NEXT_NODE.fetch_add(1, Ordering::Relaxed);
    let drive = DriveThread::start_on("vcan1", node);
    let mut s = settings(node, true);
    s.can.iface = "vcan1".into();
    s.lockstep_wait = Duration::from_millis(20);
    let mut hal = CanHal::open(s).unwrap();
    hal.activate().unwrap();
    let mut m = Measurement::default();
    for k in 0..20 {
        hal.read(k, &mut m).unwrap();
        hal.write(k, 0.1).unwrap();
    }
    assert_eq!(hal.counters().tx_enobufs, 0);
    assert!(sh("tc qdisc add dev vcan1 root tbf rate 8kbit burst 64 limit 64"), "tc tbf on vcan1 (iproute2, sch_tbf)");
    let mut errors = 0;
    for k in 20..120 {
        // Every call returns: a send that did not fit is counted and the frame is gone.
        if hal.read(k, &mut m).is_err() {
            errors += 1;
        }
        let _ = hal.write(k, 0.1);
    }
    let c = *hal.counters();
    assert!(c.tx_enobufs > 0, "{c:?}");
    assert_eq!(c.tx_errors, 0, "only ENOBUFS: {c:?}");
    assert!(errors > 0, "dropped SYNCs mean missing TPDOs, reported as errors");
    // The queue drains: the master recovers after a safe stop and a new activation.
    assert!(sh("tc qdisc del dev vcan1 root"));
    hal.safe_stop().unwrap();
    if let Err(e) = hal.activate() {
        let c = *hal.counters();
        drop(hal);
        panic!("re-activation after the queue drained: {e:?}; master {c:?}; drive {:?}", drive.finish());
    }
    for k in 120..130 {
        hal.read(k, &mut m).unwrap();
        hal.write(k, 0.1).unwrap();
    }
    let c2 = *hal.counters();
    drop(hal);
    let r = drive.finish();
    let _ = sh("ip link del vcan1");
    eprintln!(
        "ENOBUFS counted: {}, errors returned: {errors}; master {c2:?}; drive faults {:?} nmt {}",
        c.tx_enobufs, r.faults, r.nmt_commands
    );
}
