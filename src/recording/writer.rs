//! Output recordings: nexo's topics with their `ros2msg` schemas (so Foxglove and RViz
//! show them), the input messages copied through when asked, zstd chunks. The file is
//! written as `NAME.partial` and renamed when finished: a run that fails leaves no file
//! that looks complete.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;

use super::msgs::schema_text;
use super::RecordingError;

/// How chunks are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCompression {
    /// zstd at level 1: rosbag2's choice of codec, at its fastest level (depth images are
    /// float noise to a compressor; higher levels cost time for little).
    Zstd,
    Lz4,
    None,
}

impl ChunkCompression {
    pub fn parse(s: &str) -> Result<ChunkCompression, String> {
        match s {
            "zstd" => Ok(ChunkCompression::Zstd),
            "lz4" => Ok(ChunkCompression::Lz4),
            "none" => Ok(ChunkCompression::None),
            _ => Err(format!("compression {s:?}: expected zstd, lz4 or none")),
        }
    }
}

/// An MCAP file being written.
pub struct RecordingWriter {
    path: PathBuf,
    partial: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    schemas: HashMap<String, u16>,
    topics: HashMap<String, u16>,
    /// Input channel id → output channel id, for copied messages.
    copied: HashMap<u16, u16>,
    sequence: u32,
}

fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

impl RecordingWriter {
    pub fn create(
        path: &Path,
        compression: ChunkCompression,
    ) -> Result<RecordingWriter, RecordingError> {
        let partial = partial_path(path);
        let file = File::create(&partial).map_err(|e| RecordingError::io(&partial, e))?;
        let (codec, level) = match compression {
            ChunkCompression::Zstd => (Some(mcap::Compression::Zstd), 1),
            ChunkCompression::Lz4 => (Some(mcap::Compression::Lz4), 0),
            ChunkCompression::None => (None, 0),
        };
        let writer = mcap::WriteOptions::new()
            .compression(codec)
            .compression_level(level)
            // Compression on the calling thread: the runtime owns the other cores.
            .compression_threads(0)
            .profile("ros2")
            .library(format!("nexo {}", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| RecordingError::io(&partial, e))?;
        Ok(RecordingWriter {
            path: path.to_path_buf(),
            partial,
            writer: Some(writer),
            schemas: HashMap::new(),
            topics: HashMap::new(),
            copied: HashMap::new(),
            sequence: 0,
        })
    }

    fn err(&self, e: impl std::fmt::Display) -> RecordingError {
        RecordingError::io(&self.partial, e)
    }

    fn w(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.writer.as_mut().expect("writer open until finish")
    }

    /// The channel of one of nexo's topics, with the schema of `schema` (a ROS 2 type name).
    pub fn channel(&mut self, topic: &str, schema: &str) -> Result<u16, RecordingError> {
        let partial = self.partial.clone();
        if let Some(&id) = self.topics.get(topic) {
            return Ok(id);
        }
        let sid = match self.schemas.get(schema) {
            Some(&id) => id,
            None => {
                let text =
                    schema_text(schema).ok_or_else(|| self.err(format!("no schema {schema}")))?;
                let id = self
                    .w()
                    .add_schema(schema, "ros2msg", text.as_bytes())
                    .map_err(|e| RecordingError::io(&partial, e))?;
                self.schemas.insert(schema.into(), id);
                id
            }
        };
        let id = self
            .w()
            .add_channel(sid, topic, "cdr", &BTreeMap::new())
            .map_err(|e| RecordingError::io(&partial, e))?;
        self.topics.insert(topic.into(), id);
        Ok(id)
    }

    /// Writes one message on a channel of [`Self::channel`].
    pub fn write(
        &mut self,
        channel: u16,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time,
            publish_time,
        };
        let r = self.w().write_to_known_channel(&header, data);
        r.map_err(|e| self.err(e))
    }

    /// Copies an input message (its channel and schema added on first sight).
    pub fn copy(&mut self, m: &mcap::Message<'_>) -> Result<(), RecordingError> {
        let partial = self.partial.clone();
        let id = match self.copied.get(&m.channel.id) {
            Some(&id) => id,
            None => {
                let sid = match &m.channel.schema {
                    Some(s) => self
                        .w()
                        .add_schema(&s.name, &s.encoding, &s.data)
                        .map_err(|e| RecordingError::io(&partial, e))?,
                    None => 0,
                };
                let (topic, enc, meta) = (
                    m.channel.topic.clone(),
                    m.channel.message_encoding.clone(),
                    m.channel.metadata.clone(),
                );
                let id = self
                    .w()
                    .add_channel(sid, &topic, &enc, &meta)
                    .map_err(|e| RecordingError::io(&partial, e))?;
                self.copied.insert(m.channel.id, id);
                id
            }
        };
        let header = MessageHeader {
            channel_id: id,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        let r = self.w().write_to_known_channel(&header, &m.data);
        r.map_err(|e| self.err(e))
    }

    /// Writes the summary and gives the file its name.
    pub fn finish(mut self) -> Result<PathBuf, RecordingError> {
        let mut w = self.writer.take().expect("finish once");
        w.finish().map_err(|e| self.err(e))?;
        let mut buf = w.into_inner();
        std::io::Write::flush(&mut buf).map_err(|e| self.err(e))?;
        drop(buf);
        std::fs::rename(&self.partial, &self.path).map_err(|e| self.err(e))?;
        Ok(self.path.clone())
    }
}

impl Drop for RecordingWriter {
    fn drop(&mut self) {
        // Not finished: an error stopped the run. Nothing that looks complete stays.
        if let Some(w) = self.writer.take() {
            drop(w);
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}
