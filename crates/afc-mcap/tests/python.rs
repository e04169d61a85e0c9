//! Our protobuf encoder and descriptors against Google's protobuf runtime, through the
//! independent readers a user has: PyPI's `mcap` with `mcap-protobuf-support` decode a log of
//! samples with edge values (tools/mcap-summary --dump), and every field must come back as
//! written, bit for bit. Also a log in the JSON encoding. Run with `AFC_PYTHON` (tools/test
//! points it at the virtual environment of tools/python-requirements.txt), else `python3`.

use std::path::{Path, PathBuf};
use std::process::Command;

use afc_ipc::fields::{Described, Value};
use afc_ipc::{CommandSample, ControllerStart, HalStatus, MAX_STATE, ParamChange, StateSample};
use afc_mcap::{Encoding, Writer};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Every message of `path` as decoded by the Python readers: (topic, sequence, fields).
fn python_dump(path: &Path) -> Vec<serde_json::Value> {
    let python = std::env::var_os("AFC_PYTHON").unwrap_or_else(|| "python3".into());
    let out =
        Command::new(&python).arg(root().join("tools/mcap-summary")).arg("--dump").arg(path).output().unwrap_or_else(
            |e| panic!("{}: {e} (AFC_PYTHON names the Python to use; tools/test sets it)", python.display()),
        );
    assert!(
        out.status.success(),
        "mcap-summary --dump failed with {}: {}\n(tools/test installs the pinned packages of \
         tools/python-requirements.txt into a virtual environment and points AFC_PYTHON at it)",
        python.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// A double as the dump writes it: a JSON number, or a string for the non-finite ones.
fn same(got: &serde_json::Value, want: f64) -> bool {
    match got {
        serde_json::Value::String(s) => {
            (want.is_nan() && s == "nan")
                || (want == f64::INFINITY && s == "inf")
                || (want == f64::NEG_INFINITY && s == "-inf")
        }
        g => g.as_f64().is_some_and(|g| g.to_bits() == want.to_bits()),
    }
}

fn check<T: Described>(got: &serde_json::Value, v: &T) {
    for f in T::FIELDS {
        let g = &got[f.name];
        let ok = match (f.get)(v) {
            Value::U(u) => g.as_u64() == Some(u),
            Value::F(x) => same(g, x),
            Value::Fs(xs) => {
                g.as_array().is_some_and(|a| a.len() == xs.len() && a.iter().zip(xs).all(|(g, &x)| same(g, x)))
            }
        };
        assert!(ok, "{}.{}: Python read {g}, we wrote {:?}", T::SCHEMA, f.name, (f.get)(v));
    }
}

fn samples() -> (Vec<StateSample>, Vec<CommandSample>, Vec<HalStatus>) {
    let doubles = [0.0, -0.0, 1.0 / 3.0, -2.5e-310, f64::MAX, f64::MIN, f64::INFINITY, f64::NEG_INFINITY, f64::NAN];
    let ints = [0, 1, 127, 128, 16_383, 16_384, u32::MAX as u64, 1 << 53, u64::MAX];
    let mut st = Vec::new();
    let mut cm = Vec::new();
    let mut hs = Vec::new();
    for (k, (&x, &u)) in doubles.iter().zip(&ints).enumerate() {
        let order = (k % (MAX_STATE + 1)) as u32;
        let mut s = StateSample {
            seq: k as u64,
            index: u,
            t_mono_ns: u,
            hal_flags: u as u32,
            order,
            hal_pid: u as u32,
            ..Default::default()
        };
        for i in 0..order as usize {
            s.x[i] = doubles[(k + i) % doubles.len()];
        }
        st.push(s);
        cm.push(CommandSample {
            seq: k as u64,
            flags: u as u32,
            u: x,
            u_fcmac: -x,
            u_r: doubles[(k + 1) % doubles.len()],
            d_hat: 10.0,
            e: x,
            e_s: x,
            s1: x,
            s2: x,
            yd: x,
            w_norm: x,
            index: u,
            compute_ns: u,
            t_rx_mono_ns: u,
            t_mono_ns: u,
            session: u as u32,
            order,
            x: s.x,
            ..Default::default()
        });
        hs.push(HalStatus {
            seq: k as u64,
            hal_flags: u as u32,
            index: u,
            applied_u: x,
            command_seq: u,
            misses_total: u,
            consecutive_misses: u as u32,
            faults: u as u32,
            wakeup_ns: u,
            ipc_ns: u,
            ..Default::default()
        });
    }
    (st, cm, hs)
}

/// A start record and a parameter change per edge value.
fn records() -> (Vec<ControllerStart>, Vec<ParamChange>) {
    let doubles = [0.0, -0.0, 1.0 / 3.0, -2.5e-310, f64::MAX, f64::MIN, f64::INFINITY, f64::NEG_INFINITY, f64::NAN];
    let ints = [0, 1, 127, 128, 16_383, 16_384, u32::MAX as u64, 1 << 53, u64::MAX];
    let starts = doubles
        .iter()
        .zip(&ints)
        .enumerate()
        .map(|(k, (&x, &u))| ControllerStart {
            flags: u as u32,
            session: u,
            build_id: u,
            config_hash: u,
            restored_seq: u,
            changes_loaded: u,
            t_mono_ns: u,
            d_hat: x,
            w: core::array::from_fn(|i| doubles[(k + i) % doubles.len()]),
            ..Default::default()
        })
        .collect();
    let changes = doubles
        .iter()
        .zip(&ints)
        .map(|(&x, &u)| ParamChange {
            keys: u as u32,
            seq: u,
            index: u,
            session: u,
            requester_uid: u as u32,
            ref_kind: u as u32,
            gamma1: x,
            gamma2: -x,
            sigma1: x,
            sigma2: x,
            beta: x,
            ref_amplitude: x,
            ref_period: x,
            t_mono_ns: u,
            hal_pid: u as u32,
            ..Default::default()
        })
        .collect();
    (starts, changes)
}

/// JSON values equal as numbers (`-0` is read back as the integer 0, as JSON means it).
fn json_eq(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value::{Array, Number, Object};
    match (a, b) {
        (Number(x), Number(y)) => x.as_f64() == y.as_f64(),
        (Array(x), Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(x, y)| json_eq(x, y)),
        (Object(x), Object(y)) => x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| json_eq(v, w))),
        _ => a == b,
    }
}

fn round_trip(encoding: Encoding) {
    let dir = std::env::temp_dir().join(format!("afc-mcap-python-{encoding:?}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("edges.mcap");
    let (st, cm, hs) = samples();
    let (starts, changes) = records();
    let mut w = Writer::create(&path, "afc-mcap python test", encoding, 4).unwrap();
    let ch = [
        w.add_channel::<StateSample>("/state").unwrap(),
        w.add_channel::<CommandSample>("/command").unwrap(),
        w.add_channel::<HalStatus>("/hal_status").unwrap(),
        w.add_channel::<ControllerStart>("/controller_start").unwrap(),
        w.add_channel::<ParamChange>("/param_change").unwrap(),
    ];
    for k in 0..st.len() {
        let t = 1_000 + k as u64;
        w.write(ch[0], k as u32, t, t, &st[k]).unwrap();
        w.write(ch[1], k as u32, t, t, &cm[k]).unwrap();
        w.write(ch[2], k as u32, t, t, &hs[k]).unwrap();
        w.write(ch[3], k as u32, t, t, &starts[k]).unwrap();
        w.write(ch[4], k as u32, t, t, &changes[k]).unwrap();
    }
    w.finish().unwrap();
    let dump = python_dump(&path);
    assert_eq!(dump.len(), 5 * st.len());
    for (i, m) in dump.iter().enumerate() {
        let k = i / 5;
        assert_eq!(m["sequence"].as_u64(), Some(k as u64));
        match (m["topic"].as_str().unwrap(), encoding) {
            ("/state", Encoding::Protobuf) => check(&m["data"], &st[k]),
            ("/command", Encoding::Protobuf) => check(&m["data"], &cm[k]),
            ("/hal_status", Encoding::Protobuf) => check(&m["data"], &hs[k]),
            ("/controller_start", Encoding::Protobuf) => check(&m["data"], &starts[k]),
            ("/param_change", Encoding::Protobuf) => check(&m["data"], &changes[k]),
            // JSON has no NaN or infinity (they are null): compare with our own JSON instead.
            (topic, Encoding::Json) => {
                let ours = match topic {
                    "/state" => afc_ipc::fields::to_json(&st[k]),
                    "/command" => afc_ipc::fields::to_json(&cm[k]),
                    "/controller_start" => afc_ipc::fields::to_json(&starts[k]),
                    "/param_change" => afc_ipc::fields::to_json(&changes[k]),
                    _ => afc_ipc::fields::to_json(&hs[k]),
                };
                let ours: serde_json::Value = serde_json::from_str(&ours).unwrap();
                assert!(json_eq(&m["data"], &ours), "{topic} {k}: Python read {}, we wrote {ours}", m["data"]);
            }
            (t, _) => panic!("unexpected topic {t}"),
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn pythons_protobuf_runtime_reads_every_field_as_we_wrote_it() {
    round_trip(Encoding::Protobuf);
}

#[test]
fn pythons_reader_reads_the_json_encoding() {
    round_trip(Encoding::Json);
}
