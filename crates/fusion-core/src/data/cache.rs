//! The decoded-image cache: every PNG of a dataset folder decoded once into
//! one safetensors file, so that seg-train, depth-train, every fusion-train
//! run and evaluate read tensors instead of decoding PNGs
//! (`docs/dataset-format.md`, section "Decoded cache").
//!
//! ```text
//! <dataset>/.cache/decoded.safetensors     (or $FUSION_CACHE_DIR/<name>-<hash>.safetensors)
//!   rgb      u8  [n, 3, h, w]   CHW, the PNG's bytes
//!   semantic u8  [n, h, w]      raw CARLA tag ids (checked < tag count), before any remap
//!   depth_m  f32 [n, h, w]      metres, exactly as decoded (codec::decode_depth), before any clip
//!   metadata fusion.cache.version, fusion.cache.fingerprint,
//!            fusion.cache.crc32.<tensor> (per tensor), fusion.cache.dataset
//! ```
//!
//! What is stored is what the decoder returns, before any stage-specific
//! step (label remap, depth clip), so one file serves every stage and any
//! `max_depth_m` or remap table, and a cached sample is bit-identical to a
//! decoded one.
//!
//! Validity: the file records a [`Fingerprint`] of the dataset: sha256 over
//! the bytes of `dataset.json` and of every `measurements.jsonl`, and over the
//! path, size, mtime and (Unix) ctime of every PNG. Hashing the PNG bytes
//! would cost about as much as decoding them; a write to a PNG changes its
//! mtime and ctime (ctime cannot be set back by `touch` or `cp -p`), and a
//! changed frame list changes a measurements file. Files changed less than
//! [`RACY_S`] seconds before the fingerprint is taken could still change
//! within the same timestamp tick, so such a dataset is decoded but not
//! cached (git's "racy clean" rule). Each tensor's bytes carry a CRC-32
//! (`crc32fast`, already in the tree through `png`; SIMD, ~10x faster than
//! sha256 here), checked on every read as the bytes stream in, so a damaged
//! or truncated file is detected, reported in one line and rebuilt. It
//! guards against damage, not against deliberate tampering.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use rayon::prelude::*;
use safetensors::tensor::{Metadata, TensorInfo};
use safetensors::Dtype;
use sha2::{Digest, Sha256};

use super::codec::ImageKind;
use super::info::DATASET_JSON;
use super::measurements::MEASUREMENTS_JSONL;
use super::reader::Dataset;
use crate::error::{Error, Result};

/// Version of the cache layout; a file of another version is rebuilt.
pub const CACHE_VERSION: &str = "1";
/// Folder of the default cache inside a dataset folder.
pub const CACHE_DIR: &str = ".cache";
/// File name of the default cache inside [`CACHE_DIR`].
pub const CACHE_FILE: &str = "decoded.safetensors";
/// `FUSION_CACHE=off` disables the cache (every stage decodes PNGs).
pub const ENV_CACHE: &str = "FUSION_CACHE";
/// `FUSION_CACHE_DIR=<dir>` keeps caches in `<dir>` instead of the dataset folders.
pub const ENV_CACHE_DIR: &str = "FUSION_CACHE_DIR";
/// Files changed this recently when the fingerprint is taken are not cached.
pub const RACY_S: u64 = 2;
/// Chunk size of checksums and of streamed reads.
const CHUNK: usize = 4 << 20;
/// Largest header accepted (a cache header is a few hundred bytes).
const MAX_HEADER: usize = 1 << 20;

const KEY_VERSION: &str = "fusion.cache.version";
const KEY_FINGERPRINT: &str = "fusion.cache.fingerprint";
const KEY_DATASET: &str = "fusion.cache.dataset";
const KEY_CRC: &str = "fusion.cache.crc32.";

/// Tensor names of the cache file.
pub const RGB: &str = "rgb";
pub const SEMANTIC: &str = "semantic";
pub const DEPTH_M: &str = "depth_m";

/// Where decoded caches live.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CachePolicy {
    /// `<dataset>/.cache/decoded.safetensors` (the default).
    InDataset,
    /// `<dir>/<dataset folder name>-<hash of its absolute path>.safetensors`.
    Dir(PathBuf),
    /// No cache: decode the PNGs every time.
    Off,
}

impl CachePolicy {
    /// From the environment: [`ENV_CACHE`] `off` / `on` (default on), then
    /// [`ENV_CACHE_DIR`] if set and non-empty. The stages use this, so the
    /// cache, which never changes a result, stays out of their configs.
    pub fn from_env() -> Result<CachePolicy> {
        match std::env::var(ENV_CACHE).ok().as_deref() {
            None | Some("") | Some("on") | Some("1") => {}
            Some("off") | Some("0") => return Ok(CachePolicy::Off),
            Some(other) => {
                return Err(Error::invalid(
                    format!("${ENV_CACHE}"),
                    format!("{other:?}: expected on or off (environment variable)"),
                ))
            }
        }
        Ok(match std::env::var_os(ENV_CACHE_DIR) {
            Some(d) if !d.is_empty() => CachePolicy::Dir(PathBuf::from(d)),
            _ => CachePolicy::InDataset,
        })
    }

    /// The cache file of `ds`, or `None` when the cache is off.
    pub fn path_for(&self, ds: &Dataset) -> Option<PathBuf> {
        match self {
            CachePolicy::InDataset => Some(ds.root().join(CACHE_DIR).join(CACHE_FILE)),
            _ => self.file_for(ds, ""),
        }
    }

    /// Another cache file `name` of `ds` beside the decoded one (the
    /// sensor bank, [`crate::features::store`]): `<dataset>/.cache/<name>.safetensors`
    /// or `<dir>/<dataset name>-<hash>-<name>.safetensors`; `None` when off.
    pub fn file_for(&self, ds: &Dataset, name: &str) -> Option<PathBuf> {
        match self {
            CachePolicy::Off => None,
            CachePolicy::InDataset => Some(
                ds.root()
                    .join(CACHE_DIR)
                    .join(format!("{name}.safetensors")),
            ),
            CachePolicy::Dir(dir) => {
                let abs = std::fs::canonicalize(ds.root()).unwrap_or_else(|_| ds.root().into());
                let hash = hex(&Sha256::digest(abs.to_string_lossy().as_bytes()));
                let base: String = abs
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
                    .chars()
                    .map(|c| {
                        if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                            c
                        } else {
                            '_'
                        }
                    })
                    .collect();
                let suffix = if name.is_empty() {
                    String::new()
                } else {
                    format!("-{name}")
                };
                Some(dir.join(format!("{base}-{}{suffix}.safetensors", &hash[..16])))
            }
        }
    }
}

/// Which image kinds to decode or read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Parts {
    pub rgb: bool,
    pub semantic: bool,
    pub depth: bool,
}

impl Parts {
    pub const ALL: Parts = Parts {
        rgb: true,
        semantic: true,
        depth: true,
    };
}

/// Images of a dataset as decoded (see the module docs for layouts); a part
/// not asked for is empty.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    pub n: usize,
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub semantic: Vec<u8>,
    pub depth_m: Vec<f32>,
}

/// Interleaved RGB (`HWC`) to planar (`CHW`), the layout the nets read,
/// written into `chw` (same length).
pub fn hwc_to_chw_into(hwc: &[u8], chw: &mut [u8]) {
    let px = hwc.len() / 3;
    for (p, rgb) in hwc.chunks_exact(3).enumerate() {
        chw[p] = rgb[0];
        chw[px + p] = rgb[1];
        chw[2 * px + p] = rgb[2];
    }
}

/// Decodes `parts` of every sample of `ds` (in `Dataset::samples` order), in
/// parallel; the first bad image in sample order stops it with its error.
/// Every kind is decoded and checked ([`Dataset::load_frame`]), those not
/// in `parts` dropped: a dataset is refused the same way with or without
/// the cache, which holds all kinds.
pub fn decode(ds: &Dataset, parts: Parts) -> Result<Decoded> {
    let (w, h) = (ds.camera().width as usize, ds.camera().height as usize);
    let px = w * h;
    let ids: Vec<_> = ds.samples().collect();
    let n = ids.len();
    struct One {
        rgb: Vec<u8>,
        semantic: Vec<u8>,
        depth: Vec<f32>,
    }
    let decoded: Vec<Result<One>> = ids
        .par_iter()
        .map(|s| {
            let f = ds.load_frame(s.episode, s.index)?;
            let keep = |on: bool, v| if on { v } else { Vec::new() };
            Ok(One {
                rgb: keep(parts.rgb, f.rgb),
                semantic: keep(parts.semantic, f.semantic),
                depth: if parts.depth { f.depth_m } else { Vec::new() },
            })
        })
        .collect();
    let size = |on: bool, len: usize| if on { len } else { 0 };
    let mut out = Decoded {
        n,
        width: w,
        height: h,
        rgb: vec![0; size(parts.rgb, n * 3 * px)],
        semantic: Vec::with_capacity(size(parts.semantic, n * px)),
        depth_m: Vec::with_capacity(size(parts.depth, n * px)),
    };
    for (i, one) in decoded.into_iter().enumerate() {
        let one = one?;
        if parts.rgb {
            hwc_to_chw_into(&one.rgb, &mut out.rgb[i * 3 * px..(i + 1) * 3 * px]);
        }
        out.semantic.extend_from_slice(&one.semantic);
        out.depth_m.extend_from_slice(&one.depth);
    }
    Ok(out)
}

/// What a cache file must match to be valid for a dataset (module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fingerprint {
    /// sha256, hex.
    pub sha256: String,
    /// Whether a file changed less than [`RACY_S`] s before it was taken.
    pub racy: bool,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |e| Error::io(path, e)
}

/// Nanoseconds since the epoch (negative before it) of `t`.
fn nanos(t: SystemTime) -> i128 {
    match t.duration_since(SystemTime::UNIX_EPOCH) {
        Ok(d) => d.as_nanos() as i128,
        Err(e) => -(e.duration().as_nanos() as i128),
    }
}

/// The fingerprint of `ds` now (module docs): reads `dataset.json` and the
/// measurements files, stats every PNG.
pub fn fingerprint(ds: &Dataset) -> Result<Fingerprint> {
    let taken = SystemTime::now();
    let mut h = Sha256::new();
    let mut newest = i128::MIN;
    let mut file = |h: &mut Sha256, path: &Path| -> Result<()> {
        let bytes = std::fs::read(path).map_err(io(path))?;
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
        let meta = std::fs::metadata(path).map_err(io(path))?;
        newest = newest.max(changed(&meta));
        Ok(())
    };
    h.update(format!("fusion decoded cache {CACHE_VERSION}\0").as_bytes());
    file(&mut h, &ds.root().join(DATASET_JSON))?;
    for e in ds.episodes() {
        file(&mut h, &e.dir().join(MEASUREMENTS_JSONL))?;
    }
    for s in ds.samples() {
        for kind in ImageKind::ALL {
            let path = ds.image_path(kind, s.episode, s.index)?;
            let meta = std::fs::metadata(&path).map_err(io(&path))?;
            let rel = path.strip_prefix(ds.root()).unwrap_or(&path);
            h.update(rel.to_string_lossy().as_bytes());
            h.update([0]);
            h.update(meta.len().to_le_bytes());
            let m = meta.modified().map(nanos).unwrap_or(0);
            h.update(m.to_le_bytes());
            let c = changed(&meta);
            h.update(c.to_le_bytes());
            newest = newest.max(m).max(c);
        }
    }
    let racy = newest + Duration::from_secs(RACY_S).as_nanos() as i128 > nanos(taken);
    Ok(Fingerprint {
        sha256: hex(&h.finalize()),
        racy,
    })
}

/// The status-change time (ctime) on Unix, else the modification time.
fn changed(meta: &std::fs::Metadata) -> i128 {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        i128::from(meta.ctime()) * 1_000_000_000 + i128::from(meta.ctime_nsec())
    }
    #[cfg(not(unix))]
    {
        meta.modified().map(nanos).unwrap_or(0)
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// CRC-32 of `bytes` as 8 hex digits, computed over 4 MiB chunks in
/// parallel and combined in order.
pub fn checksum(bytes: &[u8]) -> String {
    let parts: Vec<crc32fast::Hasher> = bytes
        .par_chunks(CHUNK)
        .map(|c| {
            let mut h = crc32fast::Hasher::new();
            h.update(c);
            h
        })
        .collect();
    let mut h = crc32fast::Hasher::new();
    for p in &parts {
        h.combine(p);
    }
    format!("{:08x}", h.finalize())
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = vec![0u8; v.len() * 4];
    out.par_chunks_mut(4 * 4096)
        .zip(v.par_chunks(4096))
        .for_each(|(o, f)| {
            for (o, f) in o.chunks_exact_mut(4).zip(f) {
                o.copy_from_slice(&f.to_le_bytes());
            }
        });
    out
}

/// Shapes of the three tensors for `n` samples of `w` x `h`.
fn shapes(n: usize, w: usize, h: usize) -> [(&'static str, Dtype, Vec<usize>); 3] {
    [
        (RGB, Dtype::U8, vec![n, 3, h, w]),
        (SEMANTIC, Dtype::U8, vec![n, h, w]),
        (DEPTH_M, Dtype::F32, vec![n, h, w]),
    ]
}

/// Writes the cache file of `ds` at `path` atomically (creating its folder):
/// all three parts of `d` must be present.
pub fn write(path: &Path, ds: &Dataset, fp: &Fingerprint, d: &Decoded) -> Result<()> {
    let px = d.width * d.height;
    if d.rgb.len() != d.n * 3 * px || d.semantic.len() != d.n * px || d.depth_m.len() != d.n * px {
        return Err(Error::Compute(
            "decoded cache: every image kind must be decoded before writing".into(),
        ));
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    remove_stale_temp_files(path);
    let depth = f32_bytes(&d.depth_m);
    let data: [&[u8]; 3] = [&d.rgb, &d.semantic, &depth];
    let mut md = HashMap::new();
    md.insert(KEY_VERSION.to_string(), CACHE_VERSION.to_string());
    md.insert(KEY_FINGERPRINT.to_string(), fp.sha256.clone());
    md.insert(KEY_DATASET.to_string(), ds.root().display().to_string());
    let mut infos = Vec::new();
    let mut offset = 0;
    for ((name, dtype, shape), bytes) in shapes(d.n, d.width, d.height).into_iter().zip(data) {
        md.insert(format!("{KEY_CRC}{name}"), checksum(bytes));
        infos.push((
            name.to_string(),
            TensorInfo {
                dtype,
                shape,
                data_offsets: (offset, offset + bytes.len()),
            },
        ));
        offset += bytes.len();
    }
    let bad = |e: String| Error::Compute(format!("decoded cache header: {e}"));
    let metadata = Metadata::new(Some(md), infos).map_err(|e| bad(e.to_string()))?;
    let mut header = serde_json::to_vec(&metadata).map_err(|e| bad(e.to_string()))?;
    header.resize(header.len().next_multiple_of(8), b' ');
    let mut head = (header.len() as u64).to_le_bytes().to_vec();
    head.extend_from_slice(&header);
    // Sorted keys: the same dataset gives the same bytes.
    super::io::sort_header(&mut head)?;
    super::io::write_atomic_with(path, |w| {
        w.write_all(&head)?;
        for bytes in data {
            w.write_all(bytes)?;
        }
        Ok(())
    })
}

/// Removes `<file>.<pid>.<n>.tmp` files beside `path` left by writers that
/// were killed (their process no longer runs: Linux's `/proc/<pid>`; a
/// no-op elsewhere). Best effort.
fn remove_stale_temp_files(path: &Path) {
    if !cfg!(target_os = "linux") {
        return;
    }
    let (Some(dir), Some(name)) = (path.parent(), path.file_name()) else {
        return;
    };
    let prefix = format!("{}.", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = file
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_suffix(".tmp"))
        else {
            continue;
        };
        let Some(Ok(pid)) = rest.split('.').next().map(str::parse::<u32>) else {
            continue;
        };
        if pid != std::process::id() && !Path::new("/proc").join(pid.to_string()).exists() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// What [`read`] found.
#[derive(Debug)]
pub enum Lookup {
    /// A valid cache: the parts asked for.
    Hit(Decoded),
    /// No cache file.
    Missing,
    /// A well-formed cache of another dataset state or version: why.
    Stale(String),
}

/// Reads `parts` from the cache file at `path` if it is valid for `ds` with
/// fingerprint `fp`. A damaged file (unreadable, not safetensors, truncated,
/// a tensor missing, of the wrong dtype or shape, or failing its checksum)
/// is an error naming the file and the field.
pub fn read(path: &Path, ds: &Dataset, fp: &Fingerprint, parts: Parts) -> Result<Lookup> {
    let mut f = match File::open(path) {
        Ok(f) => f,
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory
            ) =>
        {
            return Ok(Lookup::Missing)
        }
        Err(e) => return Err(Error::io(path, e)),
    };
    let corrupt = |field: &str, msg: String| Error::field(path, None, field, msg);
    let file_len = f.metadata().map_err(io(path))?.len();
    let mut len8 = [0u8; 8];
    f.read_exact(&mut len8).map_err(|_| {
        corrupt(
            "header",
            format!("{file_len} bytes: too short for a safetensors file"),
        )
    })?;
    let n = u64::from_le_bytes(len8);
    if n > MAX_HEADER as u64 || 8 + n > file_len {
        return Err(corrupt(
            "header",
            format!("header length {n} does not fit the file's {file_len} bytes"),
        ));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(io(path))?;
    let metadata: Metadata = serde_json::from_slice(&header)
        .map_err(|e| corrupt("header", format!("not a safetensors header: {e}")))?;
    let expected = 8 + n + metadata.data_len() as u64;
    if expected != file_len {
        return Err(corrupt(
            "header",
            format!("the tensors need {expected} bytes but the file has {file_len} (truncated?)"),
        ));
    }
    let md = metadata.metadata().clone().unwrap_or_default();
    let get = |k: &str| md.get(k).map(String::as_str);
    match get(KEY_VERSION) {
        Some(CACHE_VERSION) => {}
        Some(v) => {
            return Ok(Lookup::Stale(format!(
                "cache version {v}, not {CACHE_VERSION}"
            )))
        }
        None => return Err(corrupt(KEY_VERSION, "missing: not a decoded cache".into())),
    }
    if get(KEY_FINGERPRINT) != Some(fp.sha256.as_str()) {
        return Ok(Lookup::Stale(
            "the dataset's files changed since it was written".into(),
        ));
    }
    let (w, h) = (ds.camera().width as usize, ds.camera().height as usize);
    let n_samples = ds.len();
    let mut out = Decoded {
        n: n_samples,
        width: w,
        height: h,
        rgb: Vec::new(),
        semantic: Vec::new(),
        depth_m: Vec::new(),
    };
    let wanted = [parts.rgb, parts.semantic, parts.depth];
    let mut jobs = Vec::new();
    for ((name, dtype, shape), want) in shapes(n_samples, w, h).into_iter().zip(wanted) {
        let field = format!("tensor {name}");
        let info = metadata
            .info(name)
            .ok_or_else(|| corrupt(&field, "missing".into()))?;
        if info.dtype != dtype || info.shape != shape {
            return Err(corrupt(
                &field,
                format!(
                    "{:?} {:?}, expected {dtype:?} {shape:?}",
                    info.dtype, info.shape
                ),
            ));
        }
        let key = format!("{KEY_CRC}{name}");
        let crc = get(&key).ok_or_else(|| corrupt(&key, "missing".into()))?;
        if want {
            let (start, end) = info.data_offsets;
            jobs.push((name, 8 + n + start as u64, end - start, crc.to_string()));
        }
    }
    // Every tensor in pieces, read and checked on all cores.
    let f = &f;
    for (name, offset, len, crc) in jobs {
        let data = if name == DEPTH_M {
            let mut v = vec![0f32; len / 4];
            let hashers = v
                .par_chunks_mut(PIECE / 4)
                .enumerate()
                .map(|(i, o)| {
                    let mut h = crc32fast::Hasher::new();
                    let mut buf = vec![0u8; CHUNK.min(o.len() * 4)];
                    let mut at = offset + (i * PIECE) as u64;
                    for o in o.chunks_mut(CHUNK / 4) {
                        let b = &mut buf[..o.len() * 4];
                        read_exact_at(f, b, at).map_err(io(path))?;
                        at += b.len() as u64;
                        h.update(b);
                        for (o, b) in o.iter_mut().zip(b.chunks_exact(4)) {
                            *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                        }
                    }
                    Ok(h)
                })
                .collect::<Result<Vec<_>>>()?;
            check_crc(path, name, &hashers, &crc)?;
            Data::F32(v)
        } else {
            let mut v = vec![0u8; len];
            let hashers = v
                .par_chunks_mut(PIECE)
                .enumerate()
                .map(|(i, o)| {
                    read_exact_at(f, o, offset + (i * PIECE) as u64).map_err(io(path))?;
                    let mut h = crc32fast::Hasher::new();
                    h.update(o);
                    Ok(h)
                })
                .collect::<Result<Vec<_>>>()?;
            check_crc(path, name, &hashers, &crc)?;
            Data::U8(v)
        };
        match (name, data) {
            (RGB, Data::U8(v)) => out.rgb = v,
            (SEMANTIC, Data::U8(v)) => out.semantic = v,
            (_, Data::F32(v)) => out.depth_m = v,
            (name, Data::U8(_)) => {
                return Err(Error::Compute(format!("decoded cache: tensor {name}")))
            }
        }
    }
    Ok(Lookup::Hit(out))
}

/// Size of the pieces a tensor is read in, in parallel.
const PIECE: usize = 16 << 20;

enum Data {
    U8(Vec<u8>),
    F32(Vec<f32>),
}

/// Errors unless the pieces' CRC-32s, combined in order, give `crc`.
fn check_crc(path: &Path, name: &str, pieces: &[crc32fast::Hasher], crc: &str) -> Result<()> {
    let mut h = crc32fast::Hasher::new();
    for p in pieces {
        h.combine(p);
    }
    if format!("{:08x}", h.finalize()) != crc {
        return Err(Error::field(
            path,
            None,
            format!("tensor {name}"),
            "checksum mismatch: the file is damaged",
        ));
    }
    Ok(())
}

/// Fills `buf` from `f` at byte `offset`, without moving a shared cursor
/// (so threads can read one file at once).
#[cfg(unix)]
fn read_exact_at(f: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(f, buf, offset)
}

#[cfg(windows)]
fn read_exact_at(f: &File, mut buf: &mut [u8], mut offset: u64) -> std::io::Result<()> {
    use std::os::windows::fs::FileExt;
    while !buf.is_empty() {
        match f.seek_read(buf, offset)? {
            0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            k => {
                buf = &mut buf[k..];
                offset += k as u64;
            }
        }
    }
    Ok(())
}

/// Whether a file can be created in `dir` (creating `dir` if needed): tried
/// before decoding for a cache, so that a read-only dataset decodes only
/// what the stage needs.
pub fn writable(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let probe = dir.join(format!(".probe.{}.tmp", std::process::id()));
    File::create(&probe).map_err(io(dir))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}
