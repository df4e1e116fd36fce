//! Writing a dataset folder, atomically per episode.
//!
//! ```text
//! DatasetWriter::create(path, spec)    creates <path>/episodes/; refuses an existing path
//!   .episode("0003")                   -> EpisodeWriter, writing into episodes/.0003.partial/
//!     .write_frame(&frame, &m) ...     three PNGs + one measurements line
//!     .finish()                        renames .0003.partial -> 0003, returns its EpisodeInfo
//! DatasetWriter::finish(episodes)      writes dataset.json last (temp file + rename)
//! ```
//!
//! An [`EpisodeWriter`] owns everything it needs, so episodes can be written
//! in parallel (`&DatasetWriter` is `Sync`, an `EpisodeWriter` is `Send`). A
//! folder without `dataset.json` is an interrupted write and readers refuse
//! it. Nothing is ever deleted: a failed episode leaves its `.partial`
//! folder for inspection. Atomicity is against interrupted processes; the
//! writer does not fsync, so it does not promise durability on power loss.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use fusion_sim::Frame;

use super::codec::{encode_depth, encode_png, encode_semantic, ImageKind};
use super::info::{DatasetInfo, DatasetSpec, EpisodeInfo, DATASET_JSON, FORMAT_VERSION};
use super::measurements::{Measurement, MEASUREMENTS_JSONL};
use super::{frame_file_name, is_valid_episode_id};
use crate::error::{Error, Result};

/// Creates a dataset folder and hands out [`EpisodeWriter`]s.
#[derive(Debug)]
pub struct DatasetWriter {
    root: PathBuf,
    spec: DatasetSpec,
}

impl DatasetWriter {
    /// Creates the folder `path` (its parents too) for a dataset described by
    /// `spec`. Refuses if `path` exists in any form, and changes nothing then.
    pub fn create(path: impl AsRef<Path>, spec: DatasetSpec) -> Result<DatasetWriter> {
        let root = path.as_ref().to_path_buf();
        spec.check()
            .map_err(|(field, msg)| Error::field(root.join(DATASET_JSON), None, field, msg))?;
        if root.symlink_metadata().is_ok() {
            return Err(Error::AlreadyExists { path: root });
        }
        if let Some(parent) = root.parent().filter(|p| !p.as_os_str().is_empty()) {
            fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        // create_dir, not create_dir_all: fails if a concurrent writer got there first.
        fs::create_dir(&root).map_err(|e| match e.kind() {
            std::io::ErrorKind::AlreadyExists => Error::AlreadyExists { path: root.clone() },
            _ => Error::io(&root, e),
        })?;
        let episodes = root.join("episodes");
        fs::create_dir(&episodes).map_err(|e| Error::io(&episodes, e))?;
        Ok(DatasetWriter { root, spec })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    /// Starts episode `id` (`[A-Za-z0-9_-]+`, unique in the dataset).
    pub fn episode(&self, id: &str) -> Result<EpisodeWriter> {
        let episodes = self.root.join("episodes");
        if !is_valid_episode_id(id) {
            return Err(Error::invalid(
                &episodes,
                format!("{id:?} is not a valid episode id (1-64 characters of A-Z a-z 0-9 _ -)"),
            ));
        }
        let final_dir = episodes.join(id);
        if final_dir.symlink_metadata().is_ok() {
            return Err(Error::AlreadyExists { path: final_dir });
        }
        let dir = episodes.join(format!(".{id}.partial"));
        fs::create_dir(&dir).map_err(|e| match e.kind() {
            std::io::ErrorKind::AlreadyExists => Error::AlreadyExists { path: dir.clone() },
            _ => Error::io(&dir, e),
        })?;
        for kind in ImageKind::ALL {
            let sub = dir.join(kind.dir_name());
            fs::create_dir(&sub).map_err(|e| Error::io(&sub, e))?;
        }
        let m_path = dir.join(MEASUREMENTS_JSONL);
        let file = File::create(&m_path).map_err(|e| Error::io(&m_path, e))?;
        Ok(EpisodeWriter {
            id: id.to_string(),
            dir,
            final_dir,
            spec: self.spec.clone(),
            measurements: BufWriter::new(file),
            m_path,
            frames: 0,
            last_frame: None,
        })
    }

    /// Records `episodes` (finished, in sampling order) and writes
    /// `dataset.json`, which marks the dataset complete.
    pub fn finish(self, episodes: Vec<EpisodeInfo>) -> Result<DatasetInfo> {
        let json_path = self.root.join(DATASET_JSON);
        let info = DatasetInfo {
            format_version: FORMAT_VERSION,
            spec: self.spec,
            episodes,
        };
        info.check()
            .map_err(|(field, msg)| Error::field(&json_path, None, field, msg))?;
        for e in &info.episodes {
            let dir = self.root.join("episodes").join(&e.id);
            if !dir.is_dir() {
                return Err(Error::invalid(
                    &dir,
                    format!(
                        "episode {} is not written (EpisodeWriter::finish not called?)",
                        e.id
                    ),
                ));
            }
        }
        let tmp = self.root.join(".dataset.json.partial");
        fs::write(&tmp, info.to_json()).map_err(|e| Error::io(&tmp, e))?;
        fs::rename(&tmp, &json_path).map_err(|e| Error::io(&json_path, e))?;
        Ok(info)
    }
}

/// Writes one episode into its temporary folder; [`finish`](Self::finish)
/// moves it into place.
#[derive(Debug)]
pub struct EpisodeWriter {
    id: String,
    dir: PathBuf,
    final_dir: PathBuf,
    spec: DatasetSpec,
    measurements: BufWriter<File>,
    m_path: PathBuf,
    frames: u32,
    last_frame: Option<u32>,
}

impl EpisodeWriter {
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Frames written so far.
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// Writes the RGB, depth and semantic PNGs of `frame` (semantic classes
    /// mapped to the dataset's tag set) and `m` as the next measurements line.
    pub fn write_frame(&mut self, frame: &Frame, m: &Measurement) -> Result<()> {
        let line = Some(self.frames as usize + 1);
        let field_err = |field: &str, msg: String| Error::field(&self.m_path, line, field, msg);
        m.check().map_err(|(field, msg)| field_err(field, msg))?;
        if m.weather != self.spec.weather {
            return Err(field_err(
                "weather",
                format!(
                    "{} differs from the dataset's {}",
                    m.weather, self.spec.weather
                ),
            ));
        }
        if let Some(prev) = self.last_frame {
            if m.frame <= prev {
                return Err(field_err(
                    "frame",
                    format!(
                        "frame {} does not follow frame {prev} (frame numbers must increase)",
                        m.frame
                    ),
                ));
            }
        }
        let (w, h) = (self.spec.camera.width, self.spec.camera.height);
        let n = (w * h) as usize;
        let name = frame_file_name(m.frame);
        let bad_frame =
            |msg: String| Error::invalid(self.dir.join(ImageKind::Rgb.dir_name()).join(&name), msg);
        if (frame.width, frame.height) != (w, h) {
            return Err(bad_frame(format!(
                "frame is {}x{}, the dataset's camera is {w}x{h}",
                frame.width, frame.height
            )));
        }
        if frame.rgb.len() != n * 3 || frame.depth_m.len() != n || frame.class.len() != n {
            return Err(bad_frame(format!(
                "frame buffers have {} RGB bytes, {} depths, {} classes for {n} pixels",
                frame.rgb.len(),
                frame.depth_m.len(),
                frame.class.len()
            )));
        }
        if let Some(i) = frame.depth_m.iter().position(|d| d.is_nan()) {
            return Err(bad_frame(format!("depth of pixel {i} is NaN")));
        }

        let tags = frame.tags(self.spec.tag_set);
        let images = [
            (ImageKind::Rgb, std::borrow::Cow::Borrowed(&frame.rgb[..])),
            (ImageKind::Depth, encode_depth(&frame.depth_m).into()),
            (ImageKind::Semantic, encode_semantic(&tags).into()),
        ];
        for (kind, pixels) in images {
            let path = self.dir.join(kind.dir_name()).join(&name);
            let png = encode_png(&pixels, w, h, &path)?;
            // Inside the .partial folder, so a plain write is atomic enough.
            fs::write(&path, png).map_err(|e| Error::io(&path, e))?;
        }
        let mut text = m.to_json_line();
        text.push('\n');
        self.measurements
            .write_all(text.as_bytes())
            .map_err(|e| Error::io(&self.m_path, e))?;
        self.frames += 1;
        self.last_frame = Some(m.frame);
        Ok(())
    }

    /// Flushes the measurements and renames the folder into place.
    pub fn finish(self) -> Result<EpisodeInfo> {
        if self.frames == 0 {
            return Err(Error::invalid(
                &self.dir,
                format!("episode {} has no frames", self.id),
            ));
        }
        let file = self
            .measurements
            .into_inner()
            .map_err(|e| Error::io(&self.m_path, e.into_error()))?;
        drop(file);
        if self.final_dir.symlink_metadata().is_ok() {
            return Err(Error::AlreadyExists {
                path: self.final_dir,
            });
        }
        fs::rename(&self.dir, &self.final_dir).map_err(|e| Error::io(&self.final_dir, e))?;
        Ok(EpisodeInfo {
            id: self.id,
            frames: self.frames,
            scenario: None,
        })
    }
}
