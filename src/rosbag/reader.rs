//! A linear pass over an MCAP file in bounded memory: the `mcap` crate's sans-io reader,
//! fed from any [`Read`] in blocks, yields the file's records one at a time (chunks are
//! decompressed as a stream). Schemas and channels are remembered as they appear; messages
//! are handed out one by one, in file order, and never collected.
//!
//! The pass must reach the end magic: a truncated or corrupt file is an error at the point
//! where it stops making sense, never a silent end of data.

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::collections::BTreeMap;
use std::fmt;
use std::io::Read;

/// The largest record (or decompressed message) the reader buffers. A joint-state message
/// of a few hundred joints is a few kilobytes; a length field beyond this is corruption, and
/// refusing it keeps a hostile file from making the reader allocate gigabytes.
pub const RECORD_LENGTH_LIMIT: usize = 64 << 20;

/// Bytes asked of the source at a time, at most.
const READ_BLOCK: usize = 1 << 20;

/// A channel as the file declares it, with its schema's name and encoding resolved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    pub topic: String,
    /// The message encoding (`cdr` for ROS 2).
    pub message_encoding: String,
    /// The schema's name (`sensor_msgs/msg/JointState`), empty for a channel without one.
    pub schema_name: String,
    /// The schema's encoding (`ros2msg`, `ros2idl`), empty for a channel without one.
    pub schema_encoding: String,
}

/// An MCAP file that cannot be read on: the byte offset reached and the reason.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagError {
    pub offset: u64,
    pub reason: String,
}

impl fmt::Display for BagError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "not a readable MCAP file (after byte {}): {}",
            self.offset, self.reason
        )
    }
}

impl std::error::Error for BagError {}

/// One message: its channel id, log time (ns) and CDR bytes (valid until the next call).
#[derive(Debug)]
pub struct Message<'a> {
    pub channel_id: u16,
    pub log_time: u64,
    pub data: &'a [u8],
}

/// See the module documentation.
pub struct BagReader<R> {
    source: R,
    reader: LinearReader,
    consumed: u64,
    schemas: BTreeMap<u16, (String, String)>,
    channels: BTreeMap<u16, ChannelInfo>,
    /// The current message's bytes, copied out of the reader's buffer (one message long).
    message: Vec<u8>,
    finished: bool,
}

impl<R: Read> BagReader<R> {
    pub fn new(source: R) -> Self {
        let options = LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_record_length_limit(RECORD_LENGTH_LIMIT);
        BagReader {
            source,
            reader: LinearReader::new_with_options(options),
            consumed: 0,
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            message: Vec::new(),
            finished: false,
        }
    }

    /// Bytes of the file read so far.
    pub fn position(&self) -> u64 {
        self.consumed
    }

    /// The channels seen so far, by id.
    pub fn channels(&self) -> &BTreeMap<u16, ChannelInfo> {
        &self.channels
    }

    /// The next message on any channel, `None` after the end magic.
    pub fn next_message(&mut self) -> Result<Option<Message<'_>>, BagError> {
        if self.finished {
            return Ok(None);
        }
        let (channel_id, log_time) = loop {
            let event = match self.reader.next_event() {
                None => {
                    self.finished = true;
                    return Ok(None);
                }
                Some(Err(e)) => {
                    let reason = match e {
                        mcap::McapError::UnexpectedEof => {
                            "the file ends in the middle of a record (truncated?)".to_owned()
                        }
                        other => other.to_string(),
                    };
                    return Err(BagError {
                        offset: self.consumed,
                        reason,
                    });
                }
                Some(Ok(event)) => event,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let want = need.clamp(1, READ_BLOCK);
                    let buffer = self.reader.insert(want);
                    let got = loop {
                        match self.source.read(buffer) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(e) => {
                                return Err(BagError {
                                    offset: self.consumed,
                                    reason: format!("read error: {e}"),
                                });
                            }
                        }
                    };
                    self.reader.notify_read(got);
                    self.consumed += got as u64;
                }
                LinearReadEvent::Record { data, opcode } => {
                    let record = match mcap::parse_record(opcode, data) {
                        Ok(r) => r,
                        Err(e) => {
                            return Err(BagError {
                                offset: self.consumed,
                                reason: format!("a record (opcode 0x{opcode:02x}) is corrupt: {e}"),
                            });
                        }
                    };
                    match record {
                        Record::Schema { header, .. } => {
                            self.schemas
                                .insert(header.id, (header.name, header.encoding));
                        }
                        Record::Channel(c) => {
                            let (schema_name, schema_encoding) = if c.schema_id == 0 {
                                (String::new(), String::new())
                            } else {
                                match self.schemas.get(&c.schema_id) {
                                    Some(s) => s.clone(),
                                    None => {
                                        return Err(BagError {
                                            offset: self.consumed,
                                            reason: format!(
                                                "channel {} ({}) names schema {}, which no \
                                                 earlier record defines",
                                                c.id, c.topic, c.schema_id
                                            ),
                                        });
                                    }
                                }
                            };
                            self.channels.insert(
                                c.id,
                                ChannelInfo {
                                    topic: c.topic,
                                    message_encoding: c.message_encoding,
                                    schema_name,
                                    schema_encoding,
                                },
                            );
                        }
                        Record::Message { header, data } => {
                            if !self.channels.contains_key(&header.channel_id) {
                                return Err(BagError {
                                    offset: self.consumed,
                                    reason: format!(
                                        "a message on channel {}, which no earlier record \
                                         defines",
                                        header.channel_id
                                    ),
                                });
                            }
                            self.message.clear();
                            self.message.extend_from_slice(&data);
                            break (header.channel_id, header.log_time);
                        }
                        _ => {}
                    }
                }
            }
        };
        Ok(Some(Message {
            channel_id,
            log_time,
            data: &self.message,
        }))
    }

    /// The bytes of the message [`Self::next_message`] gave last (empty before the first).
    pub fn current(&self) -> &[u8] {
        &self.message
    }

    /// Reads to the end, only to learn every channel (for a topic that is absent).
    pub fn read_to_end(&mut self) -> Result<(), BagError> {
        while self.next_message()?.is_some() {}
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn small_bag(compression: Option<mcap::Compression>) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(64))
            .create(&mut out)
            .unwrap();
        let schema = w
            .add_schema("sensor_msgs/msg/JointState", "ros2msg", b"")
            .unwrap();
        let a = w
            .add_channel(schema, "/joint_states", "cdr", &BTreeMap::new())
            .unwrap();
        let b = w
            .add_channel(0, "/other", "json", &BTreeMap::new())
            .unwrap();
        for i in 0..20u32 {
            let channel = if i % 3 == 0 { b } else { a };
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: i,
                log_time: u64::from(i) * 10,
                publish_time: 0,
            };
            w.write_to_known_channel(&header, &i.to_le_bytes()).unwrap();
        }
        w.finish().unwrap();
        drop(w);
        out.into_inner()
    }

    fn read_all(bytes: &[u8]) -> Result<Vec<(u16, u64, Vec<u8>)>, BagError> {
        let mut r = BagReader::new(bytes);
        let mut out = Vec::new();
        while let Some(m) = r.next_message()? {
            out.push((m.channel_id, m.log_time, m.data.to_vec()));
        }
        Ok(out)
    }

    #[test]
    fn every_message_comes_out_in_order_with_every_compression() {
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let bytes = small_bag(compression);
            let got = read_all(&bytes).unwrap();
            assert_eq!(got.len(), 20);
            for (i, (_, log_time, data)) in got.iter().enumerate() {
                assert_eq!(*log_time, i as u64 * 10);
                assert_eq!(data, &(i as u32).to_le_bytes());
            }
            let mut r = BagReader::new(&bytes[..]);
            r.read_to_end().unwrap();
            let topics: Vec<(&str, &str)> = r
                .channels()
                .values()
                .map(|c| (c.topic.as_str(), c.schema_name.as_str()))
                .collect();
            assert_eq!(
                topics,
                [
                    ("/joint_states", "sensor_msgs/msg/JointState"),
                    ("/other", "")
                ]
            );
            assert_eq!(r.position(), bytes.len() as u64);
        }
    }

    #[test]
    fn a_file_cut_anywhere_is_an_error_never_a_short_read() {
        let bytes = small_bag(Some(mcap::Compression::Zstd));
        for cut in 0..bytes.len() {
            assert!(
                read_all(&bytes[..cut]).is_err(),
                "cut at {cut} of {}",
                bytes.len()
            );
        }
    }

    #[test]
    fn flipped_bytes_never_panic() {
        let bytes = small_bag(None);
        for i in 0..bytes.len() {
            for flip in [0x01u8, 0x80, 0xFF] {
                let mut b = bytes.clone();
                b[i] ^= flip;
                let _ = read_all(&b); // an error or (for unchecked bytes) data; no panic
            }
        }
        assert!(
            BagReader::new(&b"not an mcap file"[..])
                .next_message()
                .is_err()
        );
        assert!(BagReader::new(&b""[..]).next_message().is_err());
    }
}
