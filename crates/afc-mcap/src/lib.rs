//! A small writer of MCAP files (the container Foxglove and PlotJuggler read), written for the
//! logger: messages are grouped into uncompressed chunks, each written whole and flushed, so a
//! logger killed mid-run leaves a file that a streaming reader reads up to its last complete
//! chunk. [`Writer::finish`] adds the data-end record and an indexed summary (schemas,
//! channels, statistics, chunk indexes), so a finished file opens with random access.
//!
//! The layout follows the MCAP specification: magic, a header record, schema and channel
//! records, chunks of message records, data end, the summary section, the footer, magic.
//! CRC fields are written as 0 ("not computed"), which the specification allows.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const DATA_END: u8 = 0x0F;
}

fn put_str(buf: &mut Vec<u8>, s: &str) {
    buf.extend_from_slice(&(s.len() as u32).to_le_bytes());
    buf.extend_from_slice(s.as_bytes());
}

fn record(buf: &mut Vec<u8>, opcode: u8, content: &[u8]) {
    buf.push(opcode);
    buf.extend_from_slice(&(content.len() as u64).to_le_bytes());
    buf.extend_from_slice(content);
}

#[derive(Debug, Clone)]
struct Schema {
    id: u16,
    name: String,
    encoding: String,
    data: Vec<u8>,
}

#[derive(Debug, Clone)]
struct Channel {
    id: u16,
    schema_id: u16,
    topic: String,
    encoding: String,
}

#[derive(Debug, Clone, Copy)]
struct ChunkIndex {
    start: u64,
    end: u64,
    offset: u64,
    length: u64,
    size: u64,
}

fn schema_record(s: &Schema) -> Vec<u8> {
    let mut c = Vec::new();
    c.extend_from_slice(&s.id.to_le_bytes());
    put_str(&mut c, &s.name);
    put_str(&mut c, &s.encoding);
    c.extend_from_slice(&(s.data.len() as u32).to_le_bytes());
    c.extend_from_slice(&s.data);
    let mut r = Vec::new();
    record(&mut r, op::SCHEMA, &c);
    r
}

fn channel_record(ch: &Channel) -> Vec<u8> {
    let mut c = Vec::new();
    c.extend_from_slice(&ch.id.to_le_bytes());
    c.extend_from_slice(&ch.schema_id.to_le_bytes());
    put_str(&mut c, &ch.topic);
    put_str(&mut c, &ch.encoding);
    c.extend_from_slice(&0u32.to_le_bytes()); // empty metadata map
    let mut r = Vec::new();
    record(&mut r, op::CHANNEL, &c);
    r
}

/// An MCAP file being written.
#[derive(Debug)]
pub struct Writer {
    out: BufWriter<File>,
    offset: u64,
    schemas: Vec<Schema>,
    channels: Vec<Channel>,
    chunk: Vec<u8>,
    chunk_start: u64,
    chunk_end: u64,
    chunk_count: usize,
    chunk_limit: usize,
    indexes: Vec<ChunkIndex>,
    per_channel: Vec<u64>,
    messages: u64,
    first: u64,
    last: u64,
}

impl Writer {
    /// Creates `path` and writes the magic and header. `chunk_messages` messages make a chunk.
    pub fn create(path: &Path, profile: &str, library: &str, chunk_messages: usize) -> io::Result<Writer> {
        let mut w = Writer {
            out: BufWriter::with_capacity(1 << 16, File::create(path)?),
            offset: 0,
            schemas: Vec::new(),
            channels: Vec::new(),
            chunk: Vec::with_capacity(1 << 16),
            chunk_start: u64::MAX,
            chunk_end: 0,
            chunk_count: 0,
            chunk_limit: chunk_messages.max(1),
            indexes: Vec::new(),
            per_channel: Vec::new(),
            messages: 0,
            first: u64::MAX,
            last: 0,
        };
        w.emit(MAGIC)?;
        let mut c = Vec::new();
        put_str(&mut c, profile);
        put_str(&mut c, library);
        let mut r = Vec::new();
        record(&mut r, op::HEADER, &c);
        w.emit(&r)?;
        w.out.flush()?;
        Ok(w)
    }

    fn emit(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.out.write_all(bytes)?;
        self.offset += bytes.len() as u64;
        Ok(())
    }

    /// Registers a schema (for JSON messages: encoding `jsonschema`, data the schema text).
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> io::Result<u16> {
        let s = Schema {
            id: self.schemas.len() as u16 + 1,
            name: name.into(),
            encoding: encoding.into(),
            data: data.to_vec(),
        };
        self.emit(&schema_record(&s))?;
        let id = s.id;
        self.schemas.push(s);
        Ok(id)
    }

    /// Registers a channel (a topic) with its message encoding (for example `json`).
    pub fn add_channel(&mut self, schema_id: u16, topic: &str, message_encoding: &str) -> io::Result<u16> {
        let ch = Channel {
            id: self.channels.len() as u16,
            schema_id,
            topic: topic.into(),
            encoding: message_encoding.into(),
        };
        self.emit(&channel_record(&ch))?;
        let id = ch.id;
        self.channels.push(ch);
        self.per_channel.push(0);
        Ok(id)
    }

    /// Adds a message; the chunk is written out when it holds `chunk_messages` messages.
    pub fn write(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> io::Result<()> {
        let mut c = Vec::with_capacity(22 + data.len());
        c.extend_from_slice(&channel.to_le_bytes());
        c.extend_from_slice(&sequence.to_le_bytes());
        c.extend_from_slice(&log_time.to_le_bytes());
        c.extend_from_slice(&publish_time.to_le_bytes());
        c.extend_from_slice(data);
        record(&mut self.chunk, op::MESSAGE, &c);
        self.chunk_start = self.chunk_start.min(log_time);
        self.chunk_end = self.chunk_end.max(log_time);
        self.chunk_count += 1;
        self.messages += 1;
        self.first = self.first.min(log_time);
        self.last = self.last.max(log_time);
        if let Some(n) = self.per_channel.get_mut(channel as usize) {
            *n += 1;
        }
        if self.chunk_count >= self.chunk_limit {
            self.flush_chunk()?;
        }
        Ok(())
    }

    /// Writes the pending messages as one chunk and flushes the file.
    pub fn flush_chunk(&mut self) -> io::Result<()> {
        if self.chunk_count == 0 {
            return Ok(());
        }
        let mut c = Vec::with_capacity(self.chunk.len() + 40);
        c.extend_from_slice(&self.chunk_start.to_le_bytes());
        c.extend_from_slice(&self.chunk_end.to_le_bytes());
        c.extend_from_slice(&(self.chunk.len() as u64).to_le_bytes());
        c.extend_from_slice(&0u32.to_le_bytes()); // CRC not computed
        put_str(&mut c, ""); // no compression
        c.extend_from_slice(&(self.chunk.len() as u64).to_le_bytes());
        c.extend_from_slice(&self.chunk);
        let mut r = Vec::with_capacity(c.len() + 9);
        record(&mut r, op::CHUNK, &c);
        let index = ChunkIndex {
            start: self.chunk_start,
            end: self.chunk_end,
            offset: self.offset,
            length: r.len() as u64,
            size: self.chunk.len() as u64,
        };
        self.emit(&r)?;
        self.out.flush()?;
        self.indexes.push(index);
        self.chunk.clear();
        self.chunk_count = 0;
        self.chunk_start = u64::MAX;
        self.chunk_end = 0;
        Ok(())
    }

    /// Messages written so far.
    pub fn message_count(&self) -> u64 {
        self.messages
    }

    /// Bytes written to the file so far (complete chunks and records).
    pub fn bytes_written(&self) -> u64 {
        self.offset
    }

    /// Writes the last chunk, the data end, the summary and the footer.
    pub fn finish(mut self) -> io::Result<()> {
        self.flush_chunk()?;
        let mut r = Vec::new();
        record(&mut r, op::DATA_END, &0u32.to_le_bytes());
        self.emit(&r)?;
        let summary_start = self.offset;
        let mut s = Vec::new();
        for sc in &self.schemas {
            s.extend_from_slice(&schema_record(sc));
        }
        for ch in &self.channels {
            s.extend_from_slice(&channel_record(ch));
        }
        let mut st = Vec::new();
        st.extend_from_slice(&self.messages.to_le_bytes());
        st.extend_from_slice(&(self.schemas.len() as u16).to_le_bytes());
        st.extend_from_slice(&(self.channels.len() as u32).to_le_bytes());
        st.extend_from_slice(&0u32.to_le_bytes()); // attachments
        st.extend_from_slice(&0u32.to_le_bytes()); // metadata
        st.extend_from_slice(&(self.indexes.len() as u32).to_le_bytes());
        st.extend_from_slice(&(if self.messages == 0 { 0 } else { self.first }).to_le_bytes());
        st.extend_from_slice(&self.last.to_le_bytes());
        st.extend_from_slice(&((self.per_channel.len() * 10) as u32).to_le_bytes());
        for (id, n) in self.per_channel.iter().enumerate() {
            st.extend_from_slice(&(id as u16).to_le_bytes());
            st.extend_from_slice(&n.to_le_bytes());
        }
        record(&mut s, op::STATISTICS, &st);
        for ix in &self.indexes {
            let mut c = Vec::new();
            c.extend_from_slice(&ix.start.to_le_bytes());
            c.extend_from_slice(&ix.end.to_le_bytes());
            c.extend_from_slice(&ix.offset.to_le_bytes());
            c.extend_from_slice(&ix.length.to_le_bytes());
            c.extend_from_slice(&0u32.to_le_bytes()); // no message indexes
            c.extend_from_slice(&0u64.to_le_bytes()); // message index length
            put_str(&mut c, "");
            c.extend_from_slice(&ix.size.to_le_bytes()); // compressed size
            c.extend_from_slice(&ix.size.to_le_bytes()); // uncompressed size
            record(&mut s, op::CHUNK_INDEX, &c);
        }
        self.emit(&s)?;
        let mut f = Vec::new();
        f.extend_from_slice(&summary_start.to_le_bytes());
        f.extend_from_slice(&0u64.to_le_bytes()); // no summary offsets
        f.extend_from_slice(&0u32.to_le_bytes()); // CRC not computed
        let mut r = Vec::new();
        record(&mut r, op::FOOTER, &f);
        self.emit(&r)?;
        self.emit(MAGIC)?;
        self.out.flush()?;
        self.out.get_ref().sync_all()
    }
}

/// A message read back: `(channel, sequence, log_time, data)`.
pub type Message = (u16, u32, u64, Vec<u8>);

/// Reads back the messages of a file written by [`Writer`] (also a truncated one, up to its last
/// complete chunk). For tests and diagnostics.
pub fn read_messages(bytes: &[u8]) -> Result<Vec<Message>, String> {
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err("not an MCAP file".into());
    }
    let mut out = Vec::new();
    let mut at = 8;
    let u64_at = |b: &[u8], i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap());
    while at + 9 <= bytes.len() {
        let opcode = bytes[at];
        let len = u64_at(bytes, at + 1) as usize;
        let start = at + 9;
        if start + len > bytes.len() {
            break; // truncated record: the end of what survived
        }
        let c = &bytes[start..start + len];
        if opcode == op::CHUNK {
            let size = u64_at(c, 16) as usize;
            let comp_len = u32::from_le_bytes(c[28..32].try_into().unwrap()) as usize;
            let rec_start = 32 + comp_len + 8;
            let recs = &c[rec_start..rec_start + size];
            let mut i = 0;
            while i + 9 <= recs.len() {
                let l = u64_at(recs, i + 1) as usize;
                let m = &recs[i + 9..i + 9 + l];
                if recs[i] == op::MESSAGE {
                    let ch = u16::from_le_bytes([m[0], m[1]]);
                    let seq = u32::from_le_bytes(m[2..6].try_into().unwrap());
                    out.push((ch, seq, u64_at(m, 6), m[22..].to_vec()));
                }
                i += 9 + l;
            }
        }
        if opcode == op::DATA_END {
            break;
        }
        at = start + len;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_truncation() {
        let dir = std::env::temp_dir().join(format!("afc-mcap-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.mcap");
        let mut w = Writer::create(&path, "", "afc-mcap test", 10).unwrap();
        let s = w.add_schema("T", "jsonschema", b"{\"type\":\"object\"}").unwrap();
        let ch = w.add_channel(s, "/t", "json").unwrap();
        for i in 0..95u32 {
            w.write(ch, i, 1000 + i as u64, 1000 + i as u64, format!("{{\"i\":{i}}}").as_bytes()).unwrap();
        }
        // Nine chunks are on disk now; a reader of the unfinished file sees 90 messages.
        let partial = std::fs::read(&path).unwrap();
        assert_eq!(read_messages(&partial).unwrap().len(), 90);
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let msgs = read_messages(&bytes).unwrap();
        assert_eq!(msgs.len(), 95);
        assert_eq!(msgs[94].3, b"{\"i\":94}");
        assert_eq!(&bytes[bytes.len() - 8..], MAGIC);
        // A cut in the middle of the last chunk loses only that chunk.
        assert_eq!(read_messages(&bytes[..partial.len() - 5]).unwrap().len(), 80);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
