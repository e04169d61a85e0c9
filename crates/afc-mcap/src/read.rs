//! Reading a log back, record by record, as a file cut short must be read: everything up to
//! the first record that is missing or damaged. Each chunk's CRC is checked as it is opened.

use std::collections::HashMap;
use std::sync::Arc;

use afc_ipc::fields::Described;
use afc_ipc::proto::{self, Decoded};
use afc_ipc::{CommandSample, ControllerStart, HalStatus, ParamChange, StateSample};
use mcap::read::{ChunkReader, LinearReader};
use mcap::records::Record;
use serde_json::{Map, Value};

/// A channel of the file, with its schema's name and encodings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
}

/// One message of the file.
#[derive(Debug, Clone)]
pub struct Message {
    pub channel: Arc<ChannelInfo>,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// One chunk of the file: its compression and sizes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkInfo {
    pub compression: String,
    pub compressed: u64,
    pub uncompressed: u64,
    pub messages: u64,
}

/// What [`scan`] found, messages aside.
#[derive(Debug, Clone, Default)]
pub struct Scanned {
    /// The file ends with a footer and the closing magic: its writer finished it.
    pub complete: bool,
    /// Where and why reading stopped before the end of a file that is not complete.
    pub stopped_at: Option<String>,
    pub chunks: Vec<ChunkInfo>,
    pub channels: Vec<Arc<ChannelInfo>>,
    /// The metadata records (name, key-value pairs), in file order.
    pub metadata: Vec<(String, std::collections::BTreeMap<String, String>)>,
}

fn value_of(fields: Vec<(&'static str, Decoded)>) -> Value {
    let num = |x: f64| serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number);
    let map: Map<String, Value> = fields
        .into_iter()
        .map(|(name, d)| {
            let v = match d {
                Decoded::U(u) => Value::from(u),
                Decoded::F(x) => num(x),
                Decoded::Fs(xs) => Value::Array(xs.into_iter().map(num).collect()),
            };
            (name.to_string(), v)
        })
        .collect();
    Value::Object(map)
}

impl Message {
    pub fn topic(&self) -> &str {
        &self.channel.topic
    }

    /// The message as a JSON value, whatever its encoding: a protobuf message of one of the
    /// payloads' schemas is decoded field by field (non-finite numbers become null, as in the
    /// JSON encoding), a JSON one parsed.
    pub fn value(&self) -> Result<Value, String> {
        let ch = &self.channel;
        let decoded = match (ch.message_encoding.as_str(), ch.schema_name.as_str()) {
            ("json", _) => return serde_json::from_slice(&self.data).map_err(|e| format!("{}: {e}", ch.topic)),
            ("protobuf", StateSample::SCHEMA) => proto::decode::<StateSample>(&self.data),
            ("protobuf", CommandSample::SCHEMA) => proto::decode::<CommandSample>(&self.data),
            ("protobuf", HalStatus::SCHEMA) => proto::decode::<HalStatus>(&self.data),
            ("protobuf", ControllerStart::SCHEMA) => proto::decode::<ControllerStart>(&self.data),
            ("protobuf", ParamChange::SCHEMA) => proto::decode::<ParamChange>(&self.data),
            (enc, schema) => return Err(format!("{}: no decoder for {enc} messages of {schema}", ch.topic)),
        };
        decoded.map(value_of).map_err(|e| format!("{}: {e}", ch.topic))
    }
}

/// Schemas and channels as they are read (they come inside the chunks, before their messages).
#[derive(Default)]
struct Links {
    schemas: HashMap<u16, (String, String)>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
}

impl Links {
    fn add(&mut self, record: &Record, read: &mut Scanned) {
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, (header.name.clone(), header.encoding.clone()));
            }
            Record::Channel(c) if !self.channels.contains_key(&c.id) => {
                let (schema_name, schema_encoding) = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                let info = Arc::new(ChannelInfo {
                    id: c.id,
                    topic: c.topic.clone(),
                    message_encoding: c.message_encoding.clone(),
                    schema_name,
                    schema_encoding,
                });
                read.channels.push(info.clone());
                self.channels.insert(c.id, info);
            }
            _ => {}
        }
    }
}

/// Reads `bytes` (a whole file, or what is left of one) from the start, handing each message
/// to `each`, up to the end or the first record that is cut or damaged (a chunk whose CRC does
/// not match included: none of its messages are handed on).
pub fn scan(bytes: &[u8], mut each: impl FnMut(&Message)) -> Scanned {
    let mut read = Scanned::default();
    let mut links = Links::default();
    let records = match LinearReader::new(bytes) {
        Ok(r) => r,
        Err(e) => {
            read.stopped_at = Some(format!("at byte 0: {e}"));
            return read;
        }
    };
    for record in records {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                read.stopped_at = Some(format!("after {} chunks: {e}", read.chunks.len()));
                break;
            }
        };
        match &record {
            Record::Chunk { header, data } => {
                // Decompress and check the whole chunk before handing on any of its messages.
                let mut inner = Vec::new();
                let mut failed = None;
                match ChunkReader::new(header.clone(), data) {
                    Ok(chunk) => {
                        for r in chunk {
                            match r {
                                Ok(r) => inner.push(r),
                                Err(e) => {
                                    failed = Some(e.to_string());
                                    break;
                                }
                            }
                        }
                    }
                    Err(e) => failed = Some(e.to_string()),
                }
                if let Some(e) = failed {
                    read.stopped_at = Some(format!("in chunk {}: {e}", read.chunks.len()));
                    break;
                }
                let mut messages = 0;
                for r in &inner {
                    links.add(r, &mut read);
                    if let Record::Message { header, data } = r {
                        messages += 1;
                        if let Some(channel) = links.channels.get(&header.channel_id) {
                            each(&Message {
                                channel: channel.clone(),
                                sequence: header.sequence,
                                log_time: header.log_time,
                                publish_time: header.publish_time,
                                data: data.to_vec(),
                            });
                        }
                    }
                }
                read.chunks.push(ChunkInfo {
                    compression: header.compression.clone(),
                    compressed: header.compressed_size,
                    uncompressed: header.uncompressed_size,
                    messages,
                });
            }
            Record::Footer(_) => read.complete = true,
            Record::Metadata(m) => read.metadata.push((m.name.clone(), m.metadata.clone())),
            // The summary repeats the schemas and channels; a file without chunks has them only there.
            r => links.add(r, &mut read),
        }
    }
    if !read.complete && read.stopped_at.is_none() {
        read.stopped_at = Some("no footer".into());
    }
    read
}

/// Every message of `bytes` (up to where a cut file stops) and what else [`scan`] found.
pub fn read(bytes: &[u8]) -> (Vec<Message>, Scanned) {
    let mut messages = Vec::new();
    let r = scan(bytes, |m| messages.push(m.clone()));
    (messages, r)
}
