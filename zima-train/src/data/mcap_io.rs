//! MCAP access: [`McapIndex`] indexes a file once (per topic, log-time ordered) so that random
//! access to any message — e.g. a frame by timestamp — decompresses at most one chunk and never
//! rescans the file; [`EpisodeWriter`] writes ROS 2 episodes (zstd chunks, atomic finish).
//!
//! # Indexing
//! The file is memory-mapped. When it has a summary section with chunk indexes and statistics,
//! the chunks are visited through the chunk indexes; otherwise (no summary, a damaged summary,
//! messages outside chunks, or any inconsistency) the data section is scanned linearly. A
//! damaged record there (a chunk whose CRC, compression or records are bad, or bytes that frame
//! no record) is skipped up to the next chunk that reads whole, and reported with the log-time
//! window it may have held ([`McapIndex::skipped`]); only when no readable chunk follows does the
//! scan stop, keeping everything before the damage ([`McapIndex::damage`]). Channels and schemas
//! are taken from the summary when it is readable, so a lost chunk that declared them does not
//! orphan the messages after it.
//! Each chunk is decompressed once while indexing (its CRC is checked when the writer stored
//! one). Small messages (everything but images, up to [`IndexOptions::inline_max_bytes`]) are
//! kept in the index; images are kept as a location (chunk number + offset of the record in the
//! decompressed chunk, or a file offset) and read on demand through a small chunk cache.

use super::ros2::{Header, RosCompressedImage, RosImage, RosMessage, RosString, Time};
use super::DataError;
use mcap::records::{self, Record};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use zima_core::observation::Image;

/// Largest decompressed chunk accepted (a corrupt size field beyond it is damage).
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;
/// The most bytes of decoded camera frames all open indexes keep together
/// ([`McapIndex::cached_image`]); frames beyond it are decoded on every read.
pub const FRAME_CACHE_BYTES: usize = 2 << 30;
static FRAME_CACHE_USED: AtomicUsize = AtomicUsize::new(0);
const CACHE_CHUNKS: usize = 4;
const OP_CHUNK: u8 = 0x06;
const OP_MESSAGE: u8 = 0x05;

/// What the linear scan does after a record.
enum Step {
    /// Go on at this offset.
    Next(usize),
    /// The DataEnd record ends at this offset.
    DataEnd(usize),
}

/// How a file is indexed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IndexOptions {
    /// Messages up to this size (bytes) are kept in memory by the index, except images, which
    /// are always read on demand. Larger messages are read on demand too.
    pub inline_max_bytes: usize,
    /// Whether to skip the summary and always scan linearly (for tests and for files whose
    /// summary is suspect).
    pub force_linear_scan: bool,
}

impl Default for IndexOptions {
    fn default() -> Self {
        IndexOptions { inline_max_bytes: 1 << 20, force_linear_scan: false }
    }
}

/// Which route built the index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum IndexMethod {
    /// Chunk indexes of the summary section.
    Summary,
    /// A linear scan of the data section.
    LinearScan,
}

/// A channel of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Channel id.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Schema name (`""` without schema).
    pub schema_name: String,
    /// Schema encoding (`ros2msg`).
    pub schema_encoding: String,
    /// Message encoding (`cdr`).
    pub message_encoding: String,
}

#[derive(Debug, Clone)]
enum Payload {
    Inline(Arc<[u8]>),
    Chunk { chunk: u32, offset: u64 },
    File { offset: u64, len: u64 },
}

/// One indexed message.
#[derive(Debug, Clone)]
pub struct MessageEntry {
    /// MCAP log time (ns).
    pub log_time: u64,
    /// MCAP publish time (ns).
    pub publish_time: u64,
    /// Sequence number from the record.
    pub sequence: u32,
    /// Payload size in bytes.
    pub size: usize,
    file_order: u64,
    payload: Payload,
}

/// The messages of one topic, sorted by log time (ties keep file order).
#[derive(Debug, Clone)]
pub struct TopicIndex {
    /// Topic name.
    pub topic: String,
    /// Schema name of its channel.
    pub schema_name: String,
    /// Message encoding of its channel.
    pub message_encoding: String,
    entries: Vec<MessageEntry>,
}

impl TopicIndex {
    /// Number of messages.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether it has no messages.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The entries in log-time order.
    pub fn entries(&self) -> &[MessageEntry] {
        &self.entries
    }

    /// Index of the first message with `log_time >= t` (binary search).
    pub fn first_at_or_after(&self, t: u64) -> usize {
        self.entries.partition_point(|e| e.log_time < t)
    }

    /// Index of the last message with `log_time <= t`, if any (binary search).
    pub fn last_at_or_before(&self, t: u64) -> Option<usize> {
        self.entries.partition_point(|e| e.log_time <= t).checked_sub(1)
    }

    /// Indices of the messages with `start <= log_time <= end`.
    pub fn range_inclusive(&self, start: u64, end: u64) -> std::ops::Range<usize> {
        let a = self.first_at_or_after(start);
        let b = self.entries.partition_point(|e| e.log_time <= end);
        a..b.max(a)
    }
}

#[derive(Debug)]
enum Storage {
    Mmap(memmap2::Mmap),
    Bytes(Vec<u8>),
}

impl Storage {
    fn bytes(&self) -> &[u8] {
        match self {
            Storage::Mmap(m) => m,
            Storage::Bytes(b) => b,
        }
    }
}

#[derive(Debug, Clone)]
struct ChunkLoc {
    header: records::ChunkHeader,
    data: ChunkData,
}

#[derive(Debug, Clone)]
enum ChunkData {
    File { offset: usize, len: usize },
    Owned(Arc<[u8]>),
}

#[derive(Debug, Clone)]
struct Damage {
    offset: u64,
    message: String,
    kept: u64,
}

/// Decoded frames of one index, by (topic, message index); their bytes count against
/// [`FRAME_CACHE_BYTES`] until the index is dropped.
#[derive(Debug, Default)]
struct FrameCache {
    frames: HashMap<(String, usize), Arc<Image>>,
    bytes: usize,
}

impl Drop for FrameCache {
    fn drop(&mut self) {
        FRAME_CACHE_USED.fetch_sub(self.bytes, Ordering::Relaxed);
    }
}

/// A damaged stretch `[offset, end)` of the data section that the linear scan read past.
#[derive(Debug, Clone)]
struct Skip {
    offset: u64,
    end: u64,
    message: String,
    /// Latest log time indexed before the stretch, earliest after it (`None`: none).
    before: Option<u64>,
    after: Option<u64>,
    /// Whether `after` is still being found (the first readable record after the stretch).
    open: bool,
}

/// A memory-mapped MCAP file indexed once: channels, metadata records and, per topic, every
/// message's log time and location.
#[derive(Debug)]
pub struct McapIndex {
    path: PathBuf,
    storage: Storage,
    method: IndexMethod,
    profile: String,
    library: String,
    channels: BTreeMap<u16, ChannelInfo>,
    topics: BTreeMap<String, TopicIndex>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    chunks: Vec<ChunkLoc>,
    damage: Option<Damage>,
    skips: Vec<Skip>,
    notes: Vec<String>,
    message_count: u64,
    cache: Mutex<Vec<(u32, Arc<Vec<u8>>)>>,
    frames: Mutex<FrameCache>,
}

impl McapIndex {
    /// Memory-maps and indexes `path` with default options.
    pub fn open(path: &Path) -> Result<McapIndex, DataError> {
        McapIndex::open_with(path, &IndexOptions::default())
    }

    /// Memory-maps and indexes `path`.
    ///
    /// Errors only when the file cannot be opened or is not MCAP at all; damage after a valid
    /// start is reported by [`McapIndex::damage`] while the messages before it stay indexed.
    pub fn open_with(path: &Path, options: &IndexOptions) -> Result<McapIndex, DataError> {
        let file = File::open(path).map_err(|e| DataError::io(path, e))?;
        let len = file.metadata().map_err(|e| DataError::io(path, e))?.len();
        let storage = if len == 0 {
            Storage::Bytes(Vec::new())
        } else {
            // SAFETY: the map is read-only and private to this process. Dataset files are not
            // modified while they are being read (a recorder writes `<name>.partial` and renames
            // it when done); if another process truncated the file anyway, accesses could fault,
            // which is the documented limitation of memory-mapped readers.
            let map = unsafe { memmap2::Mmap::map(&file) };
            Storage::Mmap(map.map_err(|e| DataError::io(path, e))?)
        };
        McapIndex::build(path.to_path_buf(), storage, options)
    }

    /// Indexes an in-memory file (`name` is used in errors).
    pub fn from_bytes(name: &Path, bytes: Vec<u8>, options: &IndexOptions) -> Result<McapIndex, DataError> {
        McapIndex::build(name.to_path_buf(), Storage::Bytes(bytes), options)
    }

    fn build(path: PathBuf, storage: Storage, options: &IndexOptions) -> Result<McapIndex, DataError> {
        let buf = storage.bytes();
        if buf.len() < 8 || &buf[..8] != mcap::MAGIC {
            return Err(DataError::NotMcap {
                path,
                message: if buf.len() < 8 {
                    format!("only {} bytes, shorter than the MCAP magic", buf.len())
                } else {
                    "does not start with the MCAP magic".into()
                },
            });
        }
        let mut notes = Vec::new();
        let mut built = None;
        if !options.force_linear_scan {
            match Builder::from_summary(buf, options) {
                Ok(Some(b)) => built = Some((b, IndexMethod::Summary)),
                Ok(None) => {}
                Err(e) => notes.push(format!("{}: summary index unusable ({e}); used a linear scan", path.display())),
            }
        }
        let (b, method) = match built {
            Some(x) => x,
            None => (Builder::linear(buf, options), IndexMethod::LinearScan),
        };
        if b.profile.is_none() && b.message_count == 0 {
            if let Some(d) = &b.damage {
                return Err(DataError::NotMcap { path, message: d.message.clone() });
            }
        }
        let Builder { channels, mut topics, metadata, chunks, damage, skips, profile, library, message_count, .. } = b;
        for t in topics.values_mut() {
            t.entries.sort_by_key(|e| (e.log_time, e.file_order));
        }
        Ok(McapIndex {
            path,
            method,
            profile: profile.unwrap_or_default(),
            library,
            channels,
            topics,
            metadata,
            chunks,
            damage,
            skips,
            notes,
            message_count,
            storage,
            cache: Mutex::new(Vec::new()),
            frames: Mutex::new(FrameCache::default()),
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// File size in bytes.
    pub fn size(&self) -> u64 {
        self.storage.bytes().len() as u64
    }

    /// How the index was built.
    pub fn method(&self) -> IndexMethod {
        self.method
    }

    /// The header's profile (`ros2` for ROS 2 files).
    pub fn profile(&self) -> &str {
        &self.profile
    }

    /// The header's library string.
    pub fn library(&self) -> &str {
        &self.library
    }

    /// Notes about how the file was read (e.g. an unusable summary).
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// Channels by id.
    pub fn channels(&self) -> &BTreeMap<u16, ChannelInfo> {
        &self.channels
    }

    /// Topics with at least one channel, by name.
    pub fn topics(&self) -> &BTreeMap<String, TopicIndex> {
        &self.topics
    }

    /// One topic's index.
    pub fn topic(&self, topic: &str) -> Option<&TopicIndex> {
        self.topics.get(topic)
    }

    /// Metadata records `(name, map)` in file order.
    pub fn metadata(&self) -> &[(String, BTreeMap<String, String>)] {
        &self.metadata
    }

    /// The first metadata value `key` of a record named `name`.
    pub fn metadata_value(&self, name: &str, key: &str) -> Option<&str> {
        self.metadata.iter().filter(|(n, _)| n == name).find_map(|(_, m)| m.get(key)).map(|s| s.as_str())
    }

    /// Messages indexed.
    pub fn message_count(&self) -> u64 {
        self.message_count
    }

    /// The damage that stopped indexing, if any, as an error naming the file and offset.
    pub fn damage(&self) -> Option<DataError> {
        self.damage.as_ref().map(|d| DataError::Damaged {
            path: self.path.clone(),
            offset: d.offset,
            size: self.size(),
            message: d.message.clone(),
            kept: d.kept,
        })
    }

    /// The damaged stretches the scan read past (the messages on both sides are indexed), each
    /// as an error naming the file, the bytes and the log-time window it may have held.
    pub fn skipped(&self) -> Vec<DataError> {
        self.skips
            .iter()
            .map(|s| DataError::Skipped {
                path: self.path.clone(),
                offset: s.offset,
                end: s.end,
                message: s.message.clone(),
                window: window_text(s.before, s.after),
            })
            .collect()
    }

    /// The log-time windows `(a, b)` (ns, exclusive) whose messages may have been lost in the
    /// skipped stretches: strictly after the latest message read before each and before the
    /// earliest read after it (0 and `u64::MAX` where there is none). Anything reaching into
    /// one of them may be incomplete.
    pub fn lost_windows(&self) -> Vec<(u64, u64)> {
        self.skips.iter().map(|s| (s.before.unwrap_or(0), s.after.unwrap_or(u64::MAX))).collect()
    }

    /// Log time range `(first, last)` over all messages, if any.
    pub fn time_range(&self) -> Option<(u64, u64)> {
        let first = self.topics.values().filter_map(|t| t.entries.first()).map(|e| e.log_time).min()?;
        let last = self.topics.values().filter_map(|t| t.entries.last()).map(|e| e.log_time).max()?;
        Some((first, last))
    }

    /// The payload of message `index` of `topic` (log-time order). Inline payloads are
    /// borrowed; others are read from the file (decompressing at most one chunk, cached).
    pub fn payload(&self, topic: &str, index: usize) -> Result<Cow<'_, [u8]>, DataError> {
        let t = self.topics.get(topic).ok_or_else(|| DataError::MissingTopic {
            path: self.path.clone(),
            topic: topic.into(),
            what: "asked for a message".into(),
        })?;
        let e = t.entries.get(index).ok_or_else(|| {
            DataError::msg(&self.path, topic, index, format!("no such message (topic has {})", t.len()))
        })?;
        let fail = |m: String| DataError::msg(&self.path, topic, index, m);
        match &e.payload {
            Payload::Inline(b) => Ok(Cow::Borrowed(&b[..])),
            Payload::File { offset, len } => {
                let buf = self.storage.bytes();
                let (a, b) = (*offset as usize, (*offset + *len) as usize);
                buf.get(a..b).map(Cow::Borrowed).ok_or_else(|| fail("location outside the file".into()))
            }
            Payload::Chunk { chunk, offset } => {
                let data = self.chunk_data(*chunk).map_err(fail)?;
                let off = *offset as usize;
                let (op, body) = record_at(&data, off).map_err(fail)?;
                match mcap::parse_record(op, body) {
                    Ok(Record::Message { data, .. }) => Ok(Cow::Owned(data.into_owned())),
                    Ok(_) => Err(fail("indexed location is not a message record".into())),
                    Err(err) => Err(fail(format!("message record: {err}"))),
                }
            }
        }
    }

    /// Decodes message `index` of `topic` as `M`, checking the channel's schema name.
    pub fn decode<M: RosMessage>(&self, topic: &str, index: usize) -> Result<M, DataError> {
        let bytes = self.payload(topic, index)?;
        M::decode(&bytes)
            .map_err(|e| DataError::msg(&self.path, topic, index, format!("CDR decode as {}: {e}", M::TYPE_NAME)))
    }

    /// The decoded frame of message `index` of `topic`, from the frame cache, or `decode`d and
    /// kept while all indexes together hold less than [`FRAME_CACHE_BYTES`]. Training reads
    /// every frame many times; without the cache each read decompresses its chunk and decodes
    /// the PNG/JPEG again (an eighth of the CPU samples of a Meta-World Fast training run
    /// under `perf`).
    pub fn cached_image<E>(
        &self,
        topic: &str,
        index: usize,
        decode: impl FnOnce() -> Result<Image, E>,
    ) -> Result<Arc<Image>, E> {
        let key = (topic.to_string(), index);
        if let Ok(cache) = self.frames.lock() {
            if let Some(img) = cache.frames.get(&key) {
                return Ok(img.clone());
            }
        }
        let img = Arc::new(decode()?);
        let bytes = img.data.len() + std::mem::size_of::<Image>() + topic.len() + 32;
        let reserved = FRAME_CACHE_USED
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |used| {
                (used + bytes <= FRAME_CACHE_BYTES).then_some(used + bytes)
            })
            .is_ok();
        if reserved {
            match self.frames.lock() {
                Ok(mut cache) => {
                    if cache.frames.insert(key, img.clone()).is_some() {
                        // another thread decoded it too: count one copy
                        FRAME_CACHE_USED.fetch_sub(bytes, Ordering::Relaxed);
                    } else {
                        cache.bytes += bytes;
                    }
                }
                Err(_) => {
                    FRAME_CACHE_USED.fetch_sub(bytes, Ordering::Relaxed);
                }
            }
        }
        Ok(img)
    }

    fn chunk_data(&self, chunk: u32) -> Result<Arc<Vec<u8>>, String> {
        if let Ok(cache) = self.cache.lock() {
            if let Some((_, d)) = cache.iter().find(|(c, _)| *c == chunk) {
                return Ok(d.clone());
            }
        }
        let loc = self.chunks.get(chunk as usize).ok_or("chunk number out of range")?;
        let compressed: &[u8] = match &loc.data {
            ChunkData::File { offset, len } => {
                self.storage.bytes().get(*offset..*offset + *len).ok_or("chunk outside the file")?
            }
            ChunkData::Owned(b) => b,
        };
        let data = Arc::new(decompress_chunk(&loc.header, compressed)?);
        if let Ok(mut cache) = self.cache.lock() {
            if cache.len() >= CACHE_CHUNKS {
                cache.remove(0);
            }
            cache.push((chunk, data.clone()));
        }
        Ok(data)
    }
}

/// Decompresses a chunk's records, checking size and CRC.
fn decompress_chunk(header: &records::ChunkHeader, data: &[u8]) -> Result<Vec<u8>, String> {
    let size = header.uncompressed_size;
    if size > MAX_CHUNK_BYTES {
        return Err(format!("chunk claims {size} uncompressed bytes (limit {MAX_CHUNK_BYTES})"));
    }
    let out = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, size as usize).map_err(|e| format!("zstd: {e}"))?,
        "lz4" => {
            let mut out = Vec::new();
            let dec = lz4::Decoder::new(data).map_err(|e| format!("lz4: {e}"))?;
            dec.take(size + 1).read_to_end(&mut out).map_err(|e| format!("lz4: {e}"))?;
            out
        }
        other => return Err(format!("unsupported chunk compression '{other}'")),
    };
    if out.len() as u64 != size {
        return Err(format!("chunk decompressed to {} bytes, header says {size}", out.len()));
    }
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(&out);
        if crc != header.uncompressed_crc {
            return Err(format!("chunk CRC mismatch (stored {:08x}, computed {crc:08x})", header.uncompressed_crc));
        }
    }
    Ok(out)
}

/// Reads `r` into `out` until it ends or fails (a stream cut short keeps what it decoded).
fn read_until_error(r: &mut impl Read, out: &mut Vec<u8>) {
    let mut buf = [0u8; 64 * 1024];
    while let Ok(n) = r.read(&mut buf) {
        if n == 0 || out.len() as u64 + n as u64 > MAX_CHUNK_BYTES {
            break;
        }
        out.extend_from_slice(&buf[..n]);
    }
}

/// The record (opcode, body) starting at `off` of a record stream.
fn record_at(buf: &[u8], off: usize) -> Result<(u8, &[u8]), String> {
    let head = buf.get(off..off + 9).ok_or_else(|| format!("record header at {off} past the end"))?;
    let op = head[0];
    let mut l = [0u8; 8];
    l.copy_from_slice(&head[1..9]);
    let len = u64::from_le_bytes(l);
    let start = off + 9;
    let remaining = (buf.len() - start) as u64;
    if len > remaining {
        return Err(format!("record at {off} claims {len} bytes, {remaining} remain"));
    }
    Ok((op, &buf[start..start + len as usize]))
}

fn window_text(before: Option<u64>, after: Option<u64>) -> String {
    match (before, after) {
        (Some(a), Some(b)) => format!("log times {a}..{b} ns"),
        (Some(a), None) => format!("log times after {a} ns"),
        (None, Some(b)) => format!("log times before {b} ns"),
        (None, None) => "any log time".into(),
    }
}

/// Whether a whole, readable chunk record starts at `at`: framed inside the file, its header
/// parsed, decompressed to its stated size with a matching CRC, its records framed exactly.
fn chunk_at(buf: &[u8], at: usize) -> bool {
    let Ok((op, body)) = record_at(buf, at) else { return false };
    if op != OP_CHUNK {
        return false;
    }
    let Ok(Record::Chunk { header, data }) = mcap::parse_record(op, body) else { return false };
    let Ok(records) = decompress_chunk(&header, &data) else { return false };
    let mut off = 0usize;
    while off < records.len() {
        match record_at(&records, off) {
            Ok((_, b)) => off += 9 + b.len(),
            Err(_) => return false,
        }
    }
    true
}

/// The first offset in `from..` where a readable chunk starts ([`chunk_at`]).
fn next_chunk(buf: &[u8], from: usize) -> Option<usize> {
    let mut o = from;
    while let Some(p) = buf.get(o..).and_then(|rest| rest.iter().position(|&c| c == OP_CHUNK)) {
        let at = o + p;
        if chunk_at(buf, at) {
            return Some(at);
        }
        o = at + 1;
    }
    None
}

/// Offset of `inner` inside `outer`, if it is a sub-slice.
fn offset_in(outer: &[u8], inner: &[u8]) -> Option<usize> {
    let (o, i) = (outer.as_ptr() as usize, inner.as_ptr() as usize);
    (i >= o && i + inner.len() <= o + outer.len()).then(|| i - o)
}

struct Builder<'a> {
    buf: &'a [u8],
    options: &'a IndexOptions,
    profile: Option<String>,
    library: String,
    schemas: HashMap<u16, (String, String)>,
    channels: BTreeMap<u16, ChannelInfo>,
    topics: BTreeMap<String, TopicIndex>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    chunks: Vec<ChunkLoc>,
    damage: Option<Damage>,
    skips: Vec<Skip>,
    max_time: Option<u64>,
    message_count: u64,
    last_good: u64,
}

impl<'a> Builder<'a> {
    fn new(buf: &'a [u8], options: &'a IndexOptions) -> Builder<'a> {
        Builder {
            buf,
            options,
            profile: None,
            library: String::new(),
            schemas: HashMap::new(),
            channels: BTreeMap::new(),
            topics: BTreeMap::new(),
            metadata: Vec::new(),
            chunks: Vec::new(),
            damage: None,
            skips: Vec::new(),
            max_time: None,
            message_count: 0,
            last_good: 8,
        }
    }

    fn add_schema(&mut self, header: &records::SchemaHeader) {
        self.schemas.insert(header.id, (header.name.clone(), header.encoding.clone()));
    }

    fn add_channel(&mut self, ch: &records::Channel) -> Result<(), String> {
        let (schema_name, schema_encoding) = if ch.schema_id == 0 {
            (String::new(), String::new())
        } else {
            self.schemas.get(&ch.schema_id).cloned().ok_or_else(|| {
                format!("channel {} ('{}') refers to unknown schema {}", ch.id, ch.topic, ch.schema_id)
            })?
        };
        let info = ChannelInfo {
            id: ch.id,
            topic: ch.topic.clone(),
            schema_name,
            schema_encoding,
            message_encoding: ch.message_encoding.clone(),
        };
        if let Some(t) = self.topics.get(&ch.topic) {
            if t.schema_name != info.schema_name {
                return Err(format!(
                    "topic '{}' is declared with two schemas ('{}' and '{}')",
                    ch.topic, t.schema_name, info.schema_name
                ));
            }
        } else {
            self.topics.insert(
                ch.topic.clone(),
                TopicIndex {
                    topic: ch.topic.clone(),
                    schema_name: info.schema_name.clone(),
                    message_encoding: info.message_encoding.clone(),
                    entries: Vec::new(),
                },
            );
        }
        self.channels.insert(ch.id, info);
        Ok(())
    }

    fn is_lazy(&self, channel: &ChannelInfo, len: usize) -> bool {
        len > self.options.inline_max_bytes
            || super::ros2::type_matches(&channel.schema_name, RosImage::TYPE_NAME)
            || super::ros2::type_matches(&channel.schema_name, RosCompressedImage::TYPE_NAME)
    }

    /// Adds a message; `loc` is its lazy location.
    fn add_message(&mut self, header: &records::MessageHeader, data: &[u8], loc: Payload) -> Result<(), String> {
        let ch = self
            .channels
            .get(&header.channel_id)
            .ok_or_else(|| format!("message on unknown channel {}", header.channel_id))?;
        let payload = if self.is_lazy(ch, data.len()) { loc } else { Payload::Inline(Arc::from(data)) };
        let topic = ch.topic.clone();
        let order = self.message_count;
        let t = header.log_time;
        self.max_time = Some(self.max_time.map_or(t, |m| m.max(t)));
        if let Some(s) = self.skips.last_mut().filter(|s| s.open) {
            s.after = Some(s.after.map_or(t, |a| a.min(t)));
        }
        if let Some(t) = self.topics.get_mut(&topic) {
            t.entries.push(MessageEntry {
                log_time: header.log_time,
                publish_time: header.publish_time,
                sequence: header.sequence,
                size: data.len(),
                file_order: order,
                payload,
            });
        }
        self.message_count += 1;
        Ok(())
    }

    /// Decompresses and indexes one chunk. On error nothing of the chunk is kept.
    fn add_chunk(&mut self, header: records::ChunkHeader, data: ChunkData) -> Result<(), String> {
        let compressed: &[u8] = match &data {
            ChunkData::File { offset, len } => self.buf.get(*offset..*offset + *len).ok_or("chunk outside the file")?,
            ChunkData::Owned(b) => b,
        };
        let records = decompress_chunk(&header, compressed)?;
        let number = self.chunks.len() as u32;
        // Parse everything first so a bad record leaves no half-indexed chunk behind.
        let mut parsed = Vec::new();
        let mut off = 0usize;
        while off < records.len() {
            let (op, body) = record_at(&records, off)?;
            match mcap::parse_record(op, body) {
                Ok(Record::Schema { header, .. }) => parsed.push((off, Inner::Schema(header))),
                Ok(Record::Channel(ch)) => parsed.push((off, Inner::Channel(ch))),
                Ok(Record::Message { header, data }) => {
                    parsed.push((off, Inner::Message(header, data.into_owned())));
                }
                Ok(_) => {}
                Err(e) => return Err(format!("record at chunk offset {off}: {e}")),
            }
            off += 9 + body.len();
        }
        self.chunks.push(ChunkLoc { header, data });
        for (off, rec) in parsed {
            match rec {
                Inner::Schema(h) => self.add_schema(&h),
                Inner::Channel(ch) => self.add_channel(&ch)?,
                Inner::Message(h, bytes) => {
                    self.add_message(&h, &bytes, Payload::Chunk { chunk: number, offset: off as u64 })?
                }
            }
        }
        Ok(())
    }

    /// The chunk record at `off` that runs past the end of the file: its header, then the
    /// records of what its written part decompresses to (uncompressed, zstd or lz4, streamed
    /// up to the cut), up to the last whole record, indexed as a chunk of their own. Returns
    /// the messages kept; `None` when no chunk header can be read at `off`.
    fn salvage_cut_chunk(&mut self, off: usize) -> Option<u64> {
        let buf = self.buf;
        if *buf.get(off)? != OP_CHUNK {
            return None;
        }
        let body = buf.get(off + 9..)?;
        let u64_at = |at: usize| body.get(at..at + 8).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes);
        let (start, end) = (u64_at(0)?, u64_at(8)?);
        let clen = u32::from_le_bytes(body.get(28..32)?.try_into().ok()?) as usize;
        let compression = std::str::from_utf8(body.get(32..32 + clen)?).ok()?.to_string();
        let records_len = u64_at(32 + clen)? as usize;
        let written = body.get(40 + clen..)?;
        let written = &written[..written.len().min(records_len)];
        let mut out = Vec::new();
        match compression.as_str() {
            "" => out.extend_from_slice(written),
            "zstd" => {
                let mut dec = zstd::stream::read::Decoder::new(written).ok()?;
                read_until_error(&mut dec, &mut out);
            }
            "lz4" => {
                let mut dec = lz4::Decoder::new(written).ok()?;
                read_until_error(&mut dec, &mut out);
            }
            _ => return None,
        }
        // the whole records of what was recovered
        let mut whole = 0usize;
        while let Ok((op, rec)) = record_at(&out, whole) {
            if op == 0 || mcap::parse_record(op, rec).is_err() {
                break;
            }
            whole += 9 + rec.len();
        }
        out.truncate(whole);
        if out.is_empty() {
            return Some(0);
        }
        let before = self.message_count;
        let header = records::ChunkHeader {
            message_start_time: start,
            message_end_time: end,
            uncompressed_size: out.len() as u64,
            uncompressed_crc: 0,
            compression: String::new(),
            compressed_size: out.len() as u64,
        };
        self.add_chunk(header, ChunkData::Owned(Arc::from(out))).ok()?;
        Some(self.message_count - before)
    }

    fn set_damage(&mut self, message: String) {
        self.damage = Some(Damage { offset: self.last_good, message, kept: self.message_count });
    }

    /// The damaged record at `off`: skip to the next readable chunk (`Some(offset)`), or, when
    /// none follows, record the damage that ends the scan (`None`).
    fn skip_damage(&mut self, off: usize, message: String) -> Option<usize> {
        let next = next_chunk(self.buf, off + 1)?;
        self.skips.push(Skip {
            offset: off as u64,
            end: next as u64,
            message,
            before: self.max_time,
            after: None,
            open: true,
        });
        Some(next)
    }

    /// Channels and schemas of a readable summary (the linear scan's fallback declarations; a
    /// summary that contradicts itself declares nothing more, the data section's own records
    /// still count).
    fn declare_from_summary(&mut self) {
        if let Ok(Some(summary)) = mcap::Summary::read(self.buf) {
            let _ = self.declare(&summary);
        }
    }

    /// Registers the summary's schemas and channels, in id order.
    fn declare(&mut self, summary: &mcap::Summary) -> Result<(), String> {
        let mut schema_ids: Vec<_> = summary.schemas.keys().copied().collect();
        schema_ids.sort_unstable();
        for id in schema_ids {
            if let Some(s) = summary.schemas.get(&id) {
                self.schemas.insert(id, (s.name.clone(), s.encoding.clone()));
            }
        }
        let mut channel_ids: Vec<_> = summary.channels.keys().copied().collect();
        channel_ids.sort_unstable();
        for id in channel_ids {
            if let Some(c) = summary.channels.get(&id) {
                let rec = records::Channel {
                    id,
                    schema_id: c.schema.as_ref().map(|s| s.id).unwrap_or(0),
                    topic: c.topic.clone(),
                    message_encoding: c.message_encoding.clone(),
                    metadata: c.metadata.clone(),
                };
                self.add_channel(&rec)?;
            }
        }
        Ok(())
    }

    /// Linear scan of the data section. A damaged record is skipped up to the next readable
    /// chunk; the scan stops at a damaged record no readable chunk follows. The record framing
    /// (opcode, u64 length) is walked here so offsets are exact and record bodies borrow from
    /// the file; `mcap::parse_record` parses each body.
    fn linear(buf: &'a [u8], options: &'a IndexOptions) -> Builder<'a> {
        let mut b = Builder::new(buf, options);
        b.declare_from_summary();
        let mut off = mcap::MAGIC.len();
        loop {
            b.last_good = off as u64;
            if off == buf.len() {
                b.set_damage("the file ends without a DataEnd record (truncated)".into());
                return b;
            }
            let problem = match b.linear_record(off) {
                Ok(Step::Next(end)) => {
                    off = end;
                    continue;
                }
                Ok(Step::DataEnd(end)) => {
                    b.last_good = end as u64;
                    return b;
                }
                Err(p) => p,
            };
            match b.skip_damage(off, problem.clone()) {
                Some(next) => off = next,
                None => {
                    // a chunk cut by the end of the file (a recorder that stopped mid-write):
                    // keep the messages whose records are whole in what was written
                    let problem = match b.salvage_cut_chunk(off) {
                        Some(kept) if kept > 0 => {
                            format!("{problem}; {kept} messages of the partly written chunk there were kept")
                        }
                        _ => problem,
                    };
                    b.set_damage(problem);
                    return b;
                }
            }
        }
    }

    /// Reads the record at `off` of the data section into the index.
    fn linear_record(&mut self, off: usize) -> Result<Step, String> {
        let buf = self.buf;
        let (op, body) = record_at(buf, off).map_err(|e| format!("{e} (truncated or corrupt record)"))?;
        if op == 0 {
            // no record has opcode 0: zeroed or overwritten bytes
            return Err(format!("record opcode 0x00 at byte {off} (zeroed or corrupt bytes)"));
        }
        let end = off + 9 + body.len();
        let rec = mcap::parse_record(op, body).map_err(|e| format!("record 0x{op:02x} at byte {off}: {e}"))?;
        let result = match rec {
            Record::Header(h) => {
                self.profile = Some(h.profile);
                self.library = h.library;
                Ok(())
            }
            Record::Schema { header, .. } => {
                self.add_schema(&header);
                Ok(())
            }
            Record::Channel(ch) => self.add_channel(&ch),
            Record::Message { header, data } => {
                let loc = match offset_in(buf, &data) {
                    Some(o) => Payload::File { offset: o as u64, len: data.len() as u64 },
                    None => Payload::Inline(Arc::from(&data[..])),
                };
                self.add_message(&header, &data, loc)
            }
            Record::Chunk { header, data } => {
                let loc = match offset_in(buf, &data) {
                    Some(o) => ChunkData::File { offset: o, len: data.len() },
                    None => ChunkData::Owned(Arc::from(&data[..])),
                };
                self.add_chunk(header, loc)
            }
            Record::Metadata(m) => {
                self.metadata.push((m.name, m.metadata));
                Ok(())
            }
            Record::DataEnd(_) => return Ok(Step::DataEnd(end)),
            Record::Footer(_) => Err("footer before the DataEnd record".to_string()),
            _ => Ok(()),
        };
        result.map_err(|e| format!("record 0x{op:02x} at byte {off}: {e}"))?;
        if matches!(op, OP_CHUNK | OP_MESSAGE) {
            if let Some(s) = self.skips.last_mut().filter(|s| s.open && s.after.is_some()) {
                s.open = false;
            }
        }
        Ok(Step::Next(end))
    }

    /// Index through the summary's chunk indexes. `Ok(None)` when there is no usable summary
    /// (no summary, no chunk indexes or no statistics); `Err` when it is inconsistent.
    fn from_summary(buf: &'a [u8], options: &'a IndexOptions) -> Result<Option<Builder<'a>>, String> {
        let summary = match mcap::Summary::read(buf) {
            Ok(Some(s)) => s,
            Ok(None) => return Ok(None),
            Err(e) => return Err(e.to_string()),
        };
        let Some(stats) = summary.stats.clone() else { return Ok(None) };
        if summary.chunk_indexes.is_empty() && stats.message_count > 0 {
            return Ok(None);
        }
        let mut b = Builder::new(buf, options);
        match mcap::read::LinearReader::new(buf).map(|mut r| r.next()) {
            Ok(Some(Ok(Record::Header(h)))) => {
                b.profile = Some(h.profile);
                b.library = h.library;
            }
            _ => return Err("no header record".into()),
        }
        b.declare(&summary)?;
        let mut indexes = summary.chunk_indexes.clone();
        indexes.sort_by_key(|c| c.chunk_start_offset);
        for ci in &indexes {
            let start = ci.chunk_start_offset as usize;
            let end = ci.chunk_start_offset.checked_add(ci.chunk_length).ok_or("chunk index overflows")? as usize;
            let rec = buf.get(start..end).ok_or("chunk index points outside the file")?;
            if rec.len() < 9 || rec[0] != OP_CHUNK {
                return Err(format!("chunk index at {start} does not point at a chunk"));
            }
            let (header, data) = match mcap::parse_record(OP_CHUNK, &rec[9..]) {
                Ok(Record::Chunk { header, data }) => (header, data),
                Ok(_) => return Err("not a chunk".into()),
                Err(e) => return Err(format!("chunk at {start}: {e}")),
            };
            let loc = match offset_in(buf, &data) {
                Some(o) => ChunkData::File { offset: o, len: data.len() },
                None => ChunkData::Owned(Arc::from(&data[..])),
            };
            b.add_chunk(header, loc).map_err(|e| format!("chunk at {start}: {e}"))?;
        }
        if b.message_count != stats.message_count {
            return Err(format!(
                "statistics count {} messages, the chunks hold {}",
                stats.message_count, b.message_count
            ));
        }
        for mi in &summary.metadata_indexes {
            let m = mcap::read::metadata(buf, mi).map_err(|e| format!("metadata '{}': {e}", mi.name))?;
            b.metadata.push((m.name, m.metadata));
        }
        b.last_good = buf.len() as u64;
        Ok(Some(b))
    }
}

enum Inner {
    Schema(records::SchemaHeader),
    Channel(records::Channel),
    Message(records::MessageHeader, Vec<u8>),
}

// ------------------------------------------------------------------------------------------
// Writer
// ------------------------------------------------------------------------------------------

/// Chunk compression of written files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChunkCompression {
    /// zstd (default; what the Python `mcap` writer uses too).
    #[default]
    Zstd,
    /// lz4.
    Lz4,
    /// Uncompressed chunks.
    None,
}

/// Compressed image formats the writer produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CompressedFormat {
    /// Lossless PNG.
    Png,
    /// JPEG with the given quality (1–100).
    Jpeg(u8),
}

impl CompressedFormat {
    /// The `format` string of the message (`png` / `jpeg`).
    pub fn name(self) -> &'static str {
        match self {
            CompressedFormat::Png => "png",
            CompressedFormat::Jpeg(_) => "jpeg",
        }
    }
}

/// Encodes an RGB image as PNG or JPEG bytes.
pub fn encode_compressed(image: &Image, format: CompressedFormat) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let (w, h) = (
        u32::try_from(image.width).map_err(|_| "image too wide")?,
        u32::try_from(image.height).map_err(|_| "image too tall")?,
    );
    if image.data.len() != image.width * image.height * 3 {
        return Err(format!(
            "{}x{} RGB needs {} bytes, got {}",
            w,
            h,
            image.width * image.height * 3,
            image.data.len()
        ));
    }
    let mut out = Vec::new();
    let r = match format {
        CompressedFormat::Png => {
            image::codecs::png::PngEncoder::new(&mut out).write_image(&image.data, w, h, image::ExtendedColorType::Rgb8)
        }
        CompressedFormat::Jpeg(q) => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, q.clamp(1, 100))
            .write_image(&image.data, w, h, image::ExtendedColorType::Rgb8),
    };
    r.map_err(|e| format!("{} encode: {e}", format.name()))?;
    Ok(out)
}

/// Settings of an [`EpisodeWriter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterOptions {
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    /// Chunk compression.
    pub compression: ChunkCompression,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions { chunk_size: 1 << 20, compression: ChunkCompression::Zstd }
    }
}

/// Writes ROS 2 MCAP files in zima's conventions: schemas (`ros2msg`), channels (`cdr`) and
/// messages in compressed chunks, episodes delimited by `/episode` markers.
///
/// The file is written to `<path>.partial` and renamed to `<path>` by [`EpisodeWriter::finish`],
/// so a crash never leaves a torn file under the final name (the `.partial` file is readable
/// up to its damage, and [`EpisodeWriter::end_episode`] flushes, so every ended episode
/// survives a crash).
pub struct EpisodeWriter {
    inner: Option<mcap::Writer<BufWriter<File>>>,
    path: PathBuf,
    partial: PathBuf,
    episode_topic: String,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, (u16, &'static str)>,
    sequence: u32,
    open_episode: Option<String>,
}

impl std::fmt::Debug for EpisodeWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeWriter").field("path", &self.path).field("open_episode", &self.open_episode).finish()
    }
}

impl EpisodeWriter {
    /// Starts `<path>.partial`; `episode_topic` is the marker topic (usually
    /// [`super::TopicMap::episode`]).
    pub fn create(path: &Path, episode_topic: &str, options: WriterOptions) -> Result<EpisodeWriter, DataError> {
        let mut name = path.as_os_str().to_owned();
        name.push(".partial");
        let partial = PathBuf::from(name);
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| DataError::io(path, e))?;
        }
        let file = File::create(&partial).map_err(|e| DataError::io(&partial, e))?;
        let compression = match options.compression {
            ChunkCompression::Zstd => Some(mcap::Compression::Zstd),
            ChunkCompression::Lz4 => Some(mcap::Compression::Lz4),
            ChunkCompression::None => None,
        };
        let inner = mcap::WriteOptions::new()
            .profile("ros2")
            .library(format!("zima-train/{}", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(options.chunk_size))
            .create(BufWriter::new(file))
            .map_err(|e| DataError::invalid(&partial, format!("MCAP writer: {e}")))?;
        Ok(EpisodeWriter {
            inner: Some(inner),
            path: path.to_path_buf(),
            partial,
            episode_topic: episode_topic.to_string(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequence: 0,
            open_episode: None,
        })
    }

    fn err(&self, e: impl std::fmt::Display) -> DataError {
        DataError::invalid(&self.partial, format!("MCAP writer: {e}"))
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, DataError> {
        let partial = self.partial.clone();
        self.inner.as_mut().ok_or_else(|| DataError::invalid(&partial, "writer already finished"))
    }

    /// Writes one message of type `M` on `topic` at log time `t_ns`.
    pub fn write<M: RosMessage>(&mut self, topic: &str, t_ns: u64, msg: &M) -> Result<(), DataError> {
        self.write_raw::<M>(topic, t_ns, &msg.encode())
    }

    /// Writes an already-encoded CDR message of type `M`.
    pub fn write_raw<M: RosMessage>(&mut self, topic: &str, t_ns: u64, cdr: &[u8]) -> Result<(), DataError> {
        let channel_id = match self.channels.get(topic) {
            Some((id, ty)) if *ty == M::TYPE_NAME => *id,
            Some((_, ty)) => {
                return Err(DataError::invalid(
                    &self.partial,
                    format!("topic '{topic}' already carries {ty}, not {}", M::TYPE_NAME),
                ))
            }
            None => {
                let schema_id = match self.schemas.get(M::TYPE_NAME) {
                    Some(id) => *id,
                    None => {
                        let text = M::schema_text();
                        let r = self.writer()?.add_schema(M::TYPE_NAME, "ros2msg", text.as_bytes());
                        let id = r.map_err(|e| self.err(e))?;
                        self.schemas.insert(M::TYPE_NAME, id);
                        id
                    }
                };
                let r = self.writer()?.add_channel(schema_id, topic, "cdr", &BTreeMap::new());
                let id = r.map_err(|e| self.err(e))?;
                self.channels.insert(topic.to_string(), (id, M::TYPE_NAME));
                id
            }
        };
        self.sequence = self.sequence.wrapping_add(1);
        let header = records::MessageHeader { channel_id, sequence: self.sequence, log_time: t_ns, publish_time: t_ns };
        let r = self.writer()?.write_to_known_channel(&header, cdr);
        r.map_err(|e| self.err(e))
    }

    /// Writes an RGB image as `sensor_msgs/msg/Image` (`rgb8`), header stamp = `t_ns`.
    pub fn write_rgb_image(&mut self, topic: &str, t_ns: u64, frame_id: &str, image: &Image) -> Result<(), DataError> {
        let msg = RosImage {
            header: Header { stamp: Time::from_nanos(t_ns), frame_id: frame_id.into() },
            height: u32::try_from(image.height).map_err(|_| self.err("image too tall"))?,
            width: u32::try_from(image.width).map_err(|_| self.err("image too wide"))?,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: u32::try_from(image.width * 3).map_err(|_| self.err("image too wide"))?,
            data: image.data.clone(),
        };
        self.write(topic, t_ns, &msg)
    }

    /// Writes an RGB image as `sensor_msgs/msg/CompressedImage` (PNG or JPEG).
    pub fn write_compressed_image(
        &mut self,
        topic: &str,
        t_ns: u64,
        frame_id: &str,
        image: &Image,
        format: CompressedFormat,
    ) -> Result<(), DataError> {
        let data = encode_compressed(image, format).map_err(|e| self.err(e))?;
        let msg = RosCompressedImage {
            header: Header { stamp: Time::from_nanos(t_ns), frame_id: frame_id.into() },
            format: format.name().into(),
            data,
        };
        self.write(topic, t_ns, &msg)
    }

    /// Writes an MCAP metadata record (e.g. `zima` → `{embodiment: …}`).
    pub fn write_metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<(), DataError> {
        let r = self.writer()?.write_metadata(&records::Metadata { name: name.to_string(), metadata: map });
        r.map_err(|e| self.err(e))
    }

    /// Opens episode `id` at `t_ns` (writes the begin marker).
    pub fn begin_episode(&mut self, id: &str, embodiment: &str, t_ns: u64) -> Result<(), DataError> {
        if let Some(open) = &self.open_episode {
            return Err(DataError::invalid(&self.partial, format!("episode '{open}' is still open")));
        }
        let data = serde_json::json!({"event": "begin", "episode": id, "embodiment": embodiment}).to_string();
        let topic = self.episode_topic.clone();
        self.write(&topic, t_ns, &RosString { data })?;
        self.open_episode = Some(id.to_string());
        Ok(())
    }

    /// Closes the open episode at `t_ns` (writes the end marker and flushes the chunk, so the
    /// episode survives a later crash).
    pub fn end_episode(&mut self, t_ns: u64) -> Result<(), DataError> {
        let Some(id) = self.open_episode.take() else {
            return Err(DataError::invalid(&self.partial, "end_episode without an open episode"));
        };
        let data = serde_json::json!({"event": "end", "episode": id}).to_string();
        let topic = self.episode_topic.clone();
        self.write(&topic, t_ns, &RosString { data })?;
        let r = self.writer()?.flush();
        r.map_err(|e| self.err(e))
    }

    /// Writes the summary, syncs and renames `<path>.partial` to `<path>`; returns `<path>`.
    pub fn finish(mut self) -> Result<PathBuf, DataError> {
        if let Some(open) = &self.open_episode {
            return Err(DataError::invalid(&self.partial, format!("episode '{open}' was not ended")));
        }
        let mut inner =
            self.inner.take().ok_or_else(|| DataError::invalid(&self.partial, "writer already finished"))?;
        inner.finish().map_err(|e| self.err(e))?;
        let buf = inner.into_inner();
        let file = buf.into_inner().map_err(|e| DataError::io(&self.partial, e.into_error()))?;
        file.sync_all().map_err(|e| DataError::io(&self.partial, e))?;
        drop(file);
        std::fs::rename(&self.partial, &self.path).map_err(|e| DataError::io(&self.path, e))?;
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(self.path.clone())
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl EpisodeWriter {
    /// Finishes the current chunk and flushes it to the `.partial` file without writing the
    /// summary (what survives a crash right after).
    pub fn flush(&mut self) -> Result<(), DataError> {
        let r = self.writer()?.flush();
        r.map_err(|e| self.err(e))
    }
}
