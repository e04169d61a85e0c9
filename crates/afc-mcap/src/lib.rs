//! The logger's MCAP files, written and read through the maintained `mcap` crate, with the
//! policy the logger promises on top of it:
//!
//! - messages are grouped into zstd-compressed chunks of `chunk_messages` messages, each chunk
//!   built in memory, then written whole and flushed, so a logger killed mid-run leaves a file
//!   that a streaming reader reads up to its last complete chunk;
//! - chunks carry CRCs of their data, and [`Writer::finish`] adds the data-end record (with
//!   the data section's CRC) and the summary: schemas, channels, statistics, chunk indexes and
//!   summary offsets, so a finished file opens with random access;
//! - a file is created only where none exists: a log is never overwritten;
//! - messages are protobuf ([`afc_ipc::proto`], schemas as `FileDescriptorSet`s) or, as an
//!   option for debugging, JSON with JSON schemas ([`afc_ipc::fields`]).
//!
//! [`read()`] reads a file back (also one cut short) with the same crate, checking the chunks'
//! CRCs, and [`stats()`] sums it up for `afc log stats`.

mod read;
mod stats;

use std::cell::Cell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;
use std::rc::Rc;

use afc_ipc::fields::{self, Described};
use mcap::records::MessageHeader;
use mcap::write::NoSeek;

pub use read::{ChannelInfo, ChunkInfo, Message, Scanned, read, scan};
pub use stats::{Stats, TopicStats, stats};

/// How messages are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// Protobuf messages, schemas as `FileDescriptorSet`s (compact; the default).
    Protobuf,
    /// JSON text, schemas as JSON schemas (for reading a log with a text editor).
    Json,
}

impl Encoding {
    /// MCAP's names for (message encoding, schema encoding).
    fn names(self) -> (&'static str, &'static str) {
        match self {
            Encoding::Protobuf => ("protobuf", "protobuf"),
            Encoding::Json => ("json", "jsonschema"),
        }
    }
}

/// The file under the `mcap` writer: counts what reaches the file, for rotation by size.
struct Sink {
    out: BufWriter<File>,
    written: Rc<Cell<u64>>,
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.out.write(buf)?;
        self.written.set(self.written.get() + n as u64);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

fn mcap_err(e: mcap::McapError) -> io::Error {
    match e {
        mcap::McapError::Io(e) => e,
        e => io::Error::other(e),
    }
}

/// An MCAP file being written.
pub struct Writer {
    mcap: mcap::Writer<NoSeek<Sink>>,
    written: Rc<Cell<u64>>,
    encoding: Encoding,
    chunk_messages: usize,
    in_chunk: usize,
    messages: u64,
    /// The encoded message, reused.
    bytes: Vec<u8>,
    text: String,
}

impl core::fmt::Debug for Writer {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Writer").field("encoding", &self.encoding).field("messages", &self.messages).finish()
    }
}

impl Writer {
    /// Creates `path`, which must not exist yet (`ErrorKind::AlreadyExists` otherwise), and
    /// writes the magic and header. `chunk_messages` messages make a chunk.
    pub fn create(path: &Path, library: &str, encoding: Encoding, chunk_messages: usize) -> io::Result<Writer> {
        let file = File::options().write(true).create_new(true).open(path)?;
        let written = Rc::new(Cell::new(0));
        let sink = Sink { out: BufWriter::with_capacity(1 << 16, file), written: written.clone() };
        let mcap = mcap::WriteOptions::new()
            .library(library)
            .compression(Some(mcap::Compression::Zstd))
            // One thread, this one: zstd's worker threads would compete with the control loops
            // for the CPUs, and a chunk of a thousand messages gains nothing from them.
            .compression_threads(0)
            // Chunks are ended by message count (`flush`), not by size.
            .chunk_size(None)
            // Build each chunk in memory and write it whole: the file never holds a chunk
            // whose header is still a placeholder.
            .disable_seeking(true)
            // The chunk indexes in the summary locate every chunk by time; the per-message
            // indexes (16 uncompressed bytes a message) would be a third of a compressed file
            // for a seek within a chunk of a third of a second.
            .emit_message_indexes(false)
            .create(NoSeek::new(sink))
            .map_err(mcap_err)?;
        Ok(Writer {
            mcap,
            written,
            encoding,
            chunk_messages: chunk_messages.max(1),
            in_chunk: 0,
            messages: 0,
            bytes: Vec::with_capacity(1024),
            text: String::with_capacity(1024),
        })
    }

    /// Registers `T`'s schema (once per file) and a channel of `T` messages on `topic`.
    pub fn add_channel<T: Described>(&mut self, topic: &str) -> io::Result<u16> {
        let (message_encoding, schema_encoding) = self.encoding.names();
        let schema = match self.encoding {
            Encoding::Protobuf => afc_ipc::proto::file_descriptor_set::<T>(),
            Encoding::Json => fields::json_schema::<T>().into_bytes(),
        };
        let schema_id = self.mcap.add_schema(T::SCHEMA, schema_encoding, &schema).map_err(mcap_err)?;
        self.mcap.add_channel(schema_id, topic, message_encoding, &BTreeMap::new()).map_err(mcap_err)
    }

    /// Adds a message; the chunk is written out when it holds `chunk_messages` messages.
    pub fn write<T: Described>(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        v: &T,
    ) -> io::Result<()> {
        let data: &[u8] = match self.encoding {
            Encoding::Protobuf => {
                self.bytes.clear();
                afc_ipc::proto::encode(v, &mut self.bytes);
                &self.bytes
            }
            Encoding::Json => {
                self.text.clear();
                fields::write_json(v, &mut self.text);
                self.text.as_bytes()
            }
        };
        let header = MessageHeader { channel_id: channel, sequence, log_time, publish_time };
        self.mcap.write_to_known_channel(&header, data).map_err(mcap_err)?;
        self.messages += 1;
        self.in_chunk += 1;
        if self.in_chunk >= self.chunk_messages {
            self.flush_chunk()?;
        }
        Ok(())
    }

    /// Writes the pending messages as one chunk and flushes the file.
    pub fn flush_chunk(&mut self) -> io::Result<()> {
        if self.in_chunk > 0 {
            self.in_chunk = 0;
            self.mcap.flush().map_err(mcap_err)?;
        }
        Ok(())
    }

    /// Writes a metadata record (`name` and its key-value pairs) after the pending chunk; a
    /// finished file indexes it in its summary.
    pub fn write_metadata(&mut self, name: &str, pairs: BTreeMap<String, String>) -> io::Result<()> {
        self.in_chunk = 0;
        let m = mcap::records::Metadata { name: name.into(), metadata: pairs };
        self.mcap.write_metadata(&m).map_err(mcap_err)?;
        self.mcap.flush().map_err(mcap_err)
    }

    /// Messages written so far.
    pub fn message_count(&self) -> u64 {
        self.messages
    }

    /// Bytes in the file so far (complete chunks and records).
    pub fn bytes_written(&self) -> u64 {
        self.written.get()
    }

    /// Writes the last chunk, the data end, the summary and the footer, and syncs the file.
    pub fn finish(mut self) -> io::Result<()> {
        self.mcap.finish().map_err(mcap_err)?;
        let sink = self.mcap.into_inner().into_inner();
        let file = sink.out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()
    }
}

#[cfg(test)]
mod tests;
