//! A [`SensorBank`] kept on disk, so that the frozen producers run over a
//! dataset's corrupted rows once per (dataset, producer weights,
//! corruptions) rather than once per fusion-train seed and config
//! (issue 13). It lives beside the decoded cache
//! ([`crate::data::cache`], same [`CachePolicy`]):
//!
//! ```text
//! <dataset>/.cache/bank-<key>.safetensors   (or $FUSION_CACHE_DIR/<name>-<hash>-bank-<key>.safetensors)
//!   depth.values f32 [rows, 5]    rgb.values f32 [rows, 64]
//!   depth.probes f32 [rows, 2]    rgb.probes f32 [rows, 97]  (only when built with probes:
//!                                 entropy, then the seg encoder's appearance statistics)
//!   metadata fusion.bank.key, fusion.bank.n, fusion.bank.rgb_slots,
//!            fusion.bank.depth_slots, fusion.bank.crc32.<tensor>
//! ```
//!
//! `<key>` is a sha256 over [`BANK_VERSION`], the crate version, the
//! dataset's fingerprint (the decoded cache's), the sha256 of both producer
//! files, the image side, `max_depth_m`, the extraction batch, and every
//! slot's name, seed and the operation it draws for sample 0 (so that a
//! change of a corruption's ranges changes the key). A stored bank always
//! holds the probes (the seg decoder runs on every row once), so that the
//! heads that need none (every mode but `health-conditional`) and those
//! that do share one file; they are dropped for a head that needs none. A damaged file is
//! reported and rebuilt; a dataset changed within the last seconds (the
//! decoded cache's "racy" rule) is not stored. Heads trained in parallel
//! build one bank: a lock file `<file>.lock` (`File::lock`) lets the first
//! build it while the others wait and then read it.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use fusion_sim::Rng;
use sha2::{Digest, Sha256};

use super::bank::{build_on, DepthDraw, Producers, RgbDraw, SensorBank, SensorRows, Slot};
use crate::data::cache::{checksum, fingerprint, CachePolicy};
use crate::data::{io, Dataset, Images};
use crate::error::{Error, Result};

/// Layout version of the bank file; bump it when a corruption's code or
/// the probes change what a row holds.
/// 3: the entropy probe's vectorised `exp` (ops::exp) moved its last bits.
pub const BANK_VERSION: &str = "3";
const KEY_KEY: &str = "fusion.bank.key";
const KEY_N: &str = "fusion.bank.n";
const KEY_RGB_SLOTS: &str = "fusion.bank.rgb_slots";
const KEY_DEPTH_SLOTS: &str = "fusion.bank.depth_slots";
const KEY_CRC: &str = "fusion.bank.crc32.";

/// Where a bank came from.
#[derive(Debug, Clone, PartialEq)]
pub enum BankSource {
    /// Read from this file.
    Stored(PathBuf),
    /// Computed (and stored at the path, when given).
    Built(Option<PathBuf>),
}

impl BankSource {
    pub fn describe(&self) -> String {
        match self {
            BankSource::Stored(p) => format!("read from {}", p.display()),
            BankSource::Built(Some(p)) => format!("computed, stored in {}", p.display()),
            BankSource::Built(None) => "computed (not stored)".into(),
        }
    }
}

/// What the bank of a dataset is computed from, besides its images.
pub struct BankInputs<'a> {
    pub seg_sha256: &'a str,
    pub depth_sha256: &'a str,
}

fn slot_key<D>(h: &mut Sha256, slots: &[Slot<D>], op_of: impl Fn(&Slot<D>) -> String) {
    h.update((slots.len() as u64).to_le_bytes());
    for s in slots {
        h.update(s.name.as_bytes());
        h.update([0]);
        h.update(s.seed.to_le_bytes());
        h.update(op_of(s).as_bytes());
        h.update([0]);
    }
}

/// The bank key (module docs) of a dataset with fingerprint `fp`.
fn key(
    fp: &str,
    p: &Producers<'_>,
    inputs: &BankInputs<'_>,
    side: usize,
    rgb_slots: &[Slot<RgbDraw>],
    depth_slots: &[Slot<DepthDraw>],
) -> String {
    let mut h = Sha256::new();
    h.update(format!("fusion bank {BANK_VERSION} {}\0", env!("CARGO_PKG_VERSION")).as_bytes());
    for part in [fp, inputs.seg_sha256, inputs.depth_sha256] {
        h.update(part.as_bytes());
        h.update([0]);
    }
    h.update((side as u64).to_le_bytes());
    h.update(p.max_depth_m.to_le_bytes());
    h.update((p.batch as u64).to_le_bytes());
    slot_key(&mut h, rgb_slots, |s| {
        format!("{:?}", (s.draw)(&mut Rng::derive(s.seed, 0)))
    });
    slot_key(&mut h, depth_slots, |s| {
        format!("{:?}", (s.draw)(&mut Rng::derive(s.seed, 0)))
    });
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The stored bank of `ds` (images `side` x `side`) for these producers and
/// slots, when its file is there and valid; `None` otherwise (then
/// [`build_stored`] builds it, or reports a damaged file and rebuilds it).
/// Takes no lock: a bank file is written atomically, whole or not at all.
#[allow(clippy::too_many_arguments)]
pub fn read_stored(
    p: &Producers<'_>,
    inputs: &BankInputs<'_>,
    ds: &Dataset,
    side: usize,
    rgb_slots: &[Slot<RgbDraw>],
    depth_slots: &[Slot<DepthDraw>],
    policy: &CachePolicy,
) -> Result<Option<(SensorBank, BankSource)>> {
    let fp = fingerprint(ds)?;
    let k = key(&fp.sha256, p, inputs, side, rgb_slots, depth_slots);
    let Some(path) = policy.file_for(ds, &format!("bank-{}", &k[..16])) else {
        return Ok(None);
    };
    if !path.exists() {
        return Ok(None);
    }
    Ok(read(&path, &k, p.probes)
        .ok()
        .flatten()
        .map(|bank| (bank, BankSource::Stored(path))))
}

/// The bank of `ds` (whose decoded `images` are given) from its file when
/// one with the same key is there, else built by [`build`] and stored
/// atomically. `notes` gets a line for a damaged or unusable file.
#[allow(clippy::too_many_arguments)]
pub fn build_stored(
    p: &Producers<'_>,
    inputs: &BankInputs<'_>,
    ds: &Dataset,
    images: &Images,
    rgb_slots: &[Slot<RgbDraw>],
    depth_slots: &[Slot<DepthDraw>],
    policy: &CachePolicy,
    notes: &mut Vec<String>,
) -> Result<(SensorBank, BankSource)> {
    let fp = fingerprint(ds)?;
    let k = key(&fp.sha256, p, inputs, images.side, rgb_slots, depth_slots);
    let path = policy.file_for(ds, &format!("bank-{}", &k[..16]));
    // One builder per key at a time (the pipeline trains heads in
    // parallel): a second run waits here for the first one's file, then
    // reads it. The OS releases the lock if the holder dies.
    let _lock = match &path {
        Some(path) => lock(path, notes),
        None => None,
    };
    if let Some(path) = &path {
        if path.exists() {
            match read(path, &k, p.probes) {
                Ok(Some(bank)) => return Ok((bank, BankSource::Stored(path.clone()))),
                Ok(None) => {}
                Err(e) => notes.push(format!("{e}; rebuilding it")),
            }
        }
    }
    let store = path.filter(|_| !fp.racy);
    // A stored bank gets the probes whenever the decoder is there to
    // compute them, so that any later head reuses it.
    let with_probes = Producers {
        probes: p.probes || (store.is_some() && p.decoder),
        ..*p
    };
    let clean = if rgb_slots.is_empty() && depth_slots.is_empty() {
        None
    } else {
        stored_clean(&with_probes, inputs, ds, &fp.sha256, images.side, policy).map(
            |(bank, path)| {
                notes.push(format!("clean rows taken from {}", path.display()));
                bank
            },
        )
    };
    let mut bank = build_on(&with_probes, images, clean, rgb_slots, depth_slots)?;
    let stored = match store {
        Some(path) => match write(&path, &k, &bank) {
            Ok(()) => Some(path),
            Err(e) => {
                notes.push(format!("bank not stored: {e}"));
                None
            }
        },
        None => None,
    };
    if !p.probes {
        for rows in [&mut bank.depth, &mut bank.rgb] {
            (rows.probe_dim, rows.probes) = (0, Vec::new());
        }
    }
    Ok((bank, BankSource::Built(stored)))
}

/// The stored bank of `ds` with no slots for these producers (the one of
/// the heads without corruptions), when its file is there and valid: its
/// rows are the clean and blank rows of every bank of `ds` with the same
/// producers and batch ([`build_on`]), so a bank with slots takes them from
/// it instead of encoding every clean sample again. Read with whatever
/// probes it has (`build_on` computes the missing ones); anything wrong
/// with it means the rows are computed.
fn stored_clean(
    p: &Producers<'_>,
    inputs: &BankInputs<'_>,
    ds: &Dataset,
    fp: &str,
    side: usize,
    policy: &CachePolicy,
) -> Option<(SensorBank, PathBuf)> {
    let k = key(fp, p, inputs, side, &[], &[]);
    let path = policy.file_for(ds, &format!("bank-{}", &k[..16]))?;
    if !path.exists() {
        return None;
    }
    let bank = read_rows(&path, &k).ok().flatten()?;
    Some((bank, path))
}

/// An exclusive lock on `<path>.lock` (blocking), or `None` (with a note)
/// where the folder cannot hold one.
fn lock(path: &Path, notes: &mut Vec<String>) -> Option<std::fs::File> {
    let mut name = path.as_os_str().to_owned();
    name.push(".lock");
    let lock_path = PathBuf::from(name);
    let file = path
        .parent()
        .map_or(Ok(()), std::fs::create_dir_all)
        .and_then(|()| {
            std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&lock_path)
        })
        .and_then(|f| f.lock().map(|()| f));
    match file {
        Ok(f) => Some(f),
        Err(e) => {
            notes.push(format!("{}: {e}; bank not locked", lock_path.display()));
            None
        }
    }
}

fn tensors_of(rows: &SensorRows, sensor: &str, out: &mut BTreeMap<String, Tensor>) -> Result<()> {
    let dev = Device::Cpu;
    let n = rows.len();
    out.insert(
        format!("{sensor}.values"),
        Tensor::from_slice(&rows.values, (n, rows.dim), &dev)?,
    );
    if rows.probe_dim > 0 {
        out.insert(
            format!("{sensor}.probes"),
            Tensor::from_slice(&rows.probes, (n, rows.probe_dim), &dev)?,
        );
    }
    Ok(())
}

/// Writes `bank` with key `k` to `path` atomically (creating the folder).
fn write(path: &Path, k: &str, bank: &SensorBank) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let mut tensors = BTreeMap::new();
    tensors_of(&bank.depth, "depth", &mut tensors)?;
    tensors_of(&bank.rgb, "rgb", &mut tensors)?;
    let mut md = HashMap::new();
    md.insert(KEY_KEY.to_string(), k.to_string());
    md.insert(KEY_N.to_string(), bank.n.to_string());
    md.insert(
        KEY_RGB_SLOTS.to_string(),
        serde_json::to_string(&bank.rgb_slots).unwrap_or_default(),
    );
    md.insert(
        KEY_DEPTH_SLOTS.to_string(),
        serde_json::to_string(&bank.depth_slots).unwrap_or_default(),
    );
    for (name, t) in &tensors {
        let v = t.flatten_all()?.to_vec1::<f32>()?;
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        md.insert(format!("{KEY_CRC}{name}"), checksum(&bytes));
    }
    io::save(path, &tensors, md)
}

/// The bank in `path` if its key is `k` (and it has probes when `probes`;
/// none when not); `Ok(None)` for another key; an error names a damaged file.
fn read(path: &Path, k: &str, probes: bool) -> Result<Option<SensorBank>> {
    let Some(mut bank) = read_rows(path, k)? else {
        return Ok(None);
    };
    for rows in [&mut bank.depth, &mut bank.rgb] {
        if probes && rows.probe_dim == 0 {
            return Ok(None);
        }
        if !probes {
            (rows.probe_dim, rows.probes) = (0, Vec::new());
        }
    }
    Ok(Some(bank))
}

/// The bank in `path` if its key is `k`, with the probes it holds.
fn read_rows(path: &Path, k: &str) -> Result<Option<SensorBank>> {
    let loaded = io::load(path, &Device::Cpu)?;
    let md = &loaded.metadata;
    if md.get(KEY_KEY).map(String::as_str) != Some(k) {
        return Ok(None);
    }
    let bad = |what: &str| Error::weights(path, what.to_string());
    let n: usize = md
        .get(KEY_N)
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| bad("bank file: metadata fusion.bank.n missing"))?;
    let slots = |key: &str| -> Result<Vec<String>> {
        md.get(key)
            .and_then(|v| serde_json::from_str(v).ok())
            .ok_or_else(|| bad(&format!("bank file: metadata {key} missing")))
    };
    let (rgb_slots, depth_slots) = (slots(KEY_RGB_SLOTS)?, slots(KEY_DEPTH_SLOTS)?);
    let rows_of = |sensor: &str, slots: usize| -> Result<SensorRows> {
        let mut out = SensorRows::default();
        for (part, dst) in [("values", 0), ("probes", 1)] {
            let name = format!("{sensor}.{part}");
            let Some(t) = loaded.tensors.get(&name) else {
                if part == "values" {
                    return Err(bad(&format!("bank file: tensor {name} missing")));
                }
                continue;
            };
            let (rows, dim) = t.dims2()?;
            if rows != n + 1 + slots * n {
                return Err(bad(&format!(
                    "bank file: tensor {name} has {rows} rows, expected {}",
                    n + 1 + slots * n
                )));
            }
            let v = t.flatten_all()?.to_vec1::<f32>()?;
            let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            if md.get(&format!("{KEY_CRC}{name}")) != Some(&checksum(&bytes)) {
                return Err(bad(&format!("bank file: tensor {name} fails its CRC-32")));
            }
            if dst == 0 {
                (out.dim, out.values) = (dim, v);
            } else {
                (out.probe_dim, out.probes) = (dim, v);
            }
        }
        Ok(out)
    };
    let (depth, rgb) = (
        rows_of("depth", depth_slots.len())?,
        rows_of("rgb", rgb_slots.len())?,
    );
    Ok(Some(SensorBank {
        n,
        depth,
        rgb,
        rgb_slots,
        depth_slots,
        classes: Vec::new(),
    }))
}
