//! The bus as the master sees it: a SocketCAN socket on which the kernel passes only the node's
//! own answers (TPDO1, TPDO2, SDO replies, EMCY, heartbeat) and error frames, so unrelated
//! traffic never reaches the loop.

use std::io;
use std::time::Duration;

use socketcan::{CanFilter, CanFrame, CanSocket, EmbeddedFrame, Frame, Socket, SocketOptions, StandardId};

use crate::frames::{check_node, cob};

/// A received frame: its 11-bit identifier and data, or an error frame's class bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    Data {
        id: u32,
        len: usize,
        data: [u8; 8],
    },
    /// An error frame (CAN_ERR_FLAG): the error class bits of its identifier.
    Error {
        class: u32,
    },
}

#[derive(Debug)]
pub struct Bus {
    sock: CanSocket,
}

/// The identifiers the master listens to for `node`.
pub fn master_filter_ids(node: u8) -> [u32; 5] {
    let n = node as u32;
    [cob::TPDO1 + n, cob::TPDO2 + n, cob::SDO_TX + n, cob::EMCY + n, cob::HEARTBEAT + n]
}

impl Bus {
    /// Opens `iface` for the master of `node`, with kernel filters on the node's answers and all
    /// error frames accepted.
    pub fn open_master(iface: &str, node: u8) -> io::Result<Bus> {
        let node = check_node(node).map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, format!("{e:?}")))?;
        let sock = CanSocket::open(iface)?;
        let filters: Vec<CanFilter> = master_filter_ids(node).iter().map(|&id| CanFilter::new(id, 0x7FF)).collect();
        sock.set_filters(&filters)?;
        sock.set_error_filter_accept_all()?;
        Ok(Bus { sock })
    }

    /// Opens `iface` with no filter (for peers and tests).
    pub fn open_all(iface: &str) -> io::Result<Bus> {
        Ok(Bus { sock: CanSocket::open(iface)? })
    }

    /// Sends a standard data frame.
    pub fn send(&self, id: u32, data: &[u8]) -> io::Result<()> {
        let sid = StandardId::new(id as u16)
            .filter(|_| id <= 0x7FF)
            .ok_or_else(|| io::Error::from(io::ErrorKind::InvalidInput))?;
        let frame = CanFrame::new(sid, data).ok_or_else(|| io::Error::from(io::ErrorKind::InvalidInput))?;
        self.sock.write_frame(&frame)
    }

    /// Waits up to `timeout` for a frame; `None` on timeout.
    pub fn recv(&self, timeout: Duration) -> io::Result<Option<Received>> {
        match self.sock.read_frame_timeout(timeout) {
            Ok(f) => {
                if f.is_error_frame() {
                    return Ok(Some(Received::Error { class: f.raw_id() & 0x1FFF_FFFF }));
                }
                let d = f.data();
                let mut data = [0u8; 8];
                data[..d.len()].copy_from_slice(d);
                Ok(Some(Received::Data { id: f.raw_id() & 0x7FF, len: d.len(), data }))
            }
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => Ok(None),
            Err(e) => Err(e),
        }
    }
}
