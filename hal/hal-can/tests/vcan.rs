//! On a real (virtual) CAN bus: the kernel filters of the master's socket and an SDO exchange
//! between two sockets on vcan0. Run where vcan0 exists, or through `tools/vcan-run`, which boots a
//! guest with CAN where this kernel has none. Under CI=true a missing vcan0 fails these tests;
//! elsewhere they skip with a message.

use std::time::{Duration, Instant};

use hal_can::bus::{Bus, Received};
use hal_can::{Sdo, Tpdo1, cob};

fn bus_or_skip() -> bool {
    match Bus::open_all("vcan0") {
        Ok(_) => true,
        Err(e) => {
            assert_ne!(
                std::env::var("CI").as_deref(),
                Ok("true"),
                "vcan0 is not available ({e}): under CI the vcan tests must run, through tools/vcan-run"
            );
            eprintln!("skipping: no vcan0 here ({e}); run these tests with tools/vcan-run");
            false
        }
    }
}

fn drain(bus: &Bus) -> Vec<Received> {
    let mut v = Vec::new();
    while let Ok(Some(f)) = bus.recv(Duration::from_millis(300)) {
        v.push(f);
    }
    v
}

#[test]
fn kernel_filters_pass_only_the_nodes_own_answers() {
    if !bus_or_skip() {
        return;
    }
    let node = 5u8;
    let master = Bus::open_master("vcan0", node).unwrap();
    let peer = Bus::open_all("vcan0").unwrap();
    // A flood of unrelated traffic: other nodes' PDOs and SDOs, other ids, our own requests.
    let mut sent_foreign = 0;
    for i in 0..500u32 {
        for id in
            [0x123, cob::TPDO1 + 6, cob::SDO_TX + 4, 0x7FF, cob::RPDO1 + node as u32, cob::SDO_RX + node as u32, 0x080]
        {
            peer.send(id, &i.to_le_bytes()).unwrap();
            sent_foreign += 1;
        }
    }
    let tpdo = Tpdo1 { statusword: 0x0237, position: 4242, torque: -7 };
    peer.send(cob::TPDO1 + node as u32, &tpdo.encode()).unwrap();
    let got = drain(&master);
    assert!(sent_foreign > 3000);
    assert_eq!(got.len(), 1, "frames through the filter: {got:?}");
    match got[0] {
        Received::Data { id, len, data } => {
            assert_eq!(id, cob::TPDO1 + node as u32);
            assert_eq!(Tpdo1::decode(&data[..len]), Ok(tpdo));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn an_sdo_upload_is_answered_across_the_bus() {
    if !bus_or_skip() {
        return;
    }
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
        assert!(t.elapsed() < Duration::from_secs(10), "no request");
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
        assert!(t.elapsed() < Duration::from_secs(10), "no answer");
    };
    assert_eq!(answer, Sdo::UploadOk { index: 0x6061, sub: 0, value: 10, len: 1 });
}
