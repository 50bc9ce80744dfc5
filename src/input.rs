//! A fire input as the pipeline sees it: a VDB frame sequence, the grid names, the crop box and
//! voxel budget, the velocity units and the input policy (NaN handling, scales). Every command that
//! reads fire for the flakes (run, calibrate, train from sequences, render's fire layer) reads
//! through [`FireInput::read`], so a frame is converted the same way everywhere.

use crate::error::{Error, Result};
use crate::field::FireFrame;
use crate::field::IndexBox;
use crate::input_pass::{prepare_input, InputMaxima};
use crate::neural::InputPolicy;
use crate::pipeline::{velocity_factor, VelocityUnit};
use crate::sequence::{parse_frames, Missing, Sequence};
use crate::vdb::{self, GridNames, ReadOptions, DEFAULT_MAX_VOXELS};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// How input velocities become world units per second.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Units {
    pub velocity_unit: VelocityUnit,
    /// Solver time units per frame (for [`VelocityUnit::VoxelsPerTimeUnit`], mantaflow's dt).
    pub time_units_per_frame: f32,
    /// Extra factor on the velocity after the unit conversion.
    pub velocity_scale: f32,
}

impl Default for Units {
    fn default() -> Self {
        Units {
            velocity_unit: VelocityUnit::WorldPerSecond,
            time_units_per_frame: 1.0,
            velocity_scale: 1.0,
        }
    }
}

impl Units {
    pub fn validate(&self) -> Result<()> {
        if !(self.time_units_per_frame.is_finite() && self.time_units_per_frame > 0.0) {
            return Err(Error::param(
                "time_units_per_frame",
                format!(
                    "must be a finite number > 0, got {}",
                    self.time_units_per_frame
                ),
            ));
        }
        if !self.velocity_scale.is_finite() {
            return Err(Error::param(
                "velocity_scale",
                format!("must be finite, got {}", self.velocity_scale),
            ));
        }
        Ok(())
    }
}

/// One frame of an input on disk.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameFile {
    pub frame: i64,
    pub path: PathBuf,
}

/// A fire sequence and how to read it.
#[derive(Clone, Debug)]
pub struct FireInput {
    /// The frame pattern (`fire.$F4.vdb`, `fire_####.vdb`, a single file).
    pub pattern: String,
    /// The frames asked for (`None`: every frame on disk).
    pub frames: Option<Vec<i64>>,
    pub missing: Missing,
    pub names: GridNames,
    pub bbox: Option<IndexBox>,
    pub max_voxels: u64,
    pub units: Units,
    pub policy: InputPolicy,
    /// Frames per second (voxels-per-frame units need it).
    pub fps: f32,
    /// Detect the source before a run (`--source`; [`crate::source::resolve_spec`]); `None`: use
    /// the fields as they are.
    pub source: Option<crate::source::SourceRequest>,
    /// What the detection found (set by [`crate::source::resolve_spec`]).
    pub detection: Option<crate::source::Detection>,
}

impl FireInput {
    /// An input with the default names, budget, units and policy.
    pub fn new(pattern: impl Into<String>) -> Self {
        FireInput {
            pattern: pattern.into(),
            frames: None,
            missing: Missing::Error,
            names: GridNames::default(),
            bbox: None,
            max_voxels: DEFAULT_MAX_VOXELS,
            units: Units::default(),
            policy: InputPolicy::default(),
            fps: 24.0,
            source: None,
            detection: None,
        }
    }

    /// Parse a frame list ("1001-1100", "1-100x2", "1,5,10-12") into [`FireInput::frames`].
    pub fn with_frame_list(mut self, spec: &str) -> Result<Self> {
        self.frames = Some(parse_frames(spec)?);
        Ok(self)
    }

    pub fn sequence(&self) -> Result<Sequence> {
        Sequence::parse(&self.pattern)
    }

    /// The frames to read, resolved on disk with the missing-frame policy; an error when none is
    /// found.
    ///
    /// Without a frame list the frames are those on disk, and a gap between the first and the
    /// last is a missing frame like a requested one: an error by default (a run would otherwise
    /// step once across it, compressing the fire's time), the closest earlier frame with
    /// [`Missing::Hold`], left out only with [`Missing::Skip`].
    pub fn resolve(&self) -> Result<Vec<FrameFile>> {
        let seq = self.sequence()?;
        let gapless;
        let mut frames = self.frames.as_deref();
        if frames.is_none() && !seq.is_single() && self.missing != Missing::Skip {
            let on_disk = seq.discover()?;
            if let Some(&(first_missing, _)) = crate::sequence::gaps(&on_disk).first() {
                match self.missing {
                    Missing::Error => {
                        return Err(Error::MissingFrame {
                            path: seq.path_for(first_missing),
                            frame: first_missing,
                        })
                    }
                    _ => {
                        let (a, b) = (on_disk[0], on_disk[on_disk.len() - 1]);
                        let n = (b as i128 - a as i128 + 1) as u64;
                        if n > crate::sequence::MAX_FRAMES {
                            return Err(Error::param(
                                "missing",
                                format!(
                                    "input {}: holding frames {a}..{b} would make {n} frames, over the limit of {}",
                                    self.pattern,
                                    crate::sequence::MAX_FRAMES
                                ),
                            ));
                        }
                        gapless = (a..=b).collect::<Vec<i64>>();
                        frames = Some(&gapless);
                    }
                }
            }
        }
        let sources = seq.resolve(frames, self.missing)?;
        if sources.is_empty() {
            return Err(Error::invalid(
                crate::error::Subject::named(format!("input {}", self.pattern)),
                "no frames found on disk",
            ));
        }
        Ok(sources
            .into_iter()
            .map(|s| FrameFile {
                frame: s.frame,
                path: s.path,
            })
            .collect())
    }

    pub fn read_options(&self, frame: i64) -> ReadOptions {
        ReadOptions {
            names: self.names.clone(),
            bbox: self.bbox,
            max_voxels: self.max_voxels,
            frame,
            flame_fuel: true,
        }
    }

    /// Read frame `frame` from `path` with the grid names, NaN policy, scales and unit conversion
    /// (velocities in world units per second afterwards). Only the grids the flake methods use
    /// (density, temperature, velocity; no flame or fuel: [`ReadOptions::flame_fuel`]).
    pub fn read(&self, frame: i64, path: &std::path::Path) -> Result<FireFrame> {
        self.read_reusing(frame, path, None)
    }

    /// [`FireInput::read`] into the arrays of a frame the caller is done with
    /// ([`vdb::read_frame_reusing`]).
    pub fn read_reusing(
        &self,
        frame: i64,
        path: &std::path::Path,
        reuse: Option<FireFrame>,
    ) -> Result<FireFrame> {
        Ok(self.read_measured(frame, path, reuse, None)?.0)
    }

    /// [`FireInput::read_reusing`] that first shows `sample` the raw frame (stored units, before
    /// the policy and the scales, with flame and fuel: what the source measurement reads). The
    /// frame returned is the one `read_reusing` gives (flame and fuel dropped, or taken by
    /// `sample`: a reader keeps them to read the next sampled frame's into, see
    /// [`FireInput::read_measured`]).
    pub fn read_reusing_sampled(
        &self,
        frame: i64,
        path: &std::path::Path,
        reuse: Option<FireFrame>,
        sample: &mut dyn FnMut(&mut FireFrame),
    ) -> Result<FireFrame> {
        Ok(self.read_measured(frame, path, reuse, Some(sample))?.0)
    }

    /// [`FireInput::read_reusing`] (with `sample`: [`FireInput::read_reusing_sampled`]) and the
    /// maxima of the frame it gives, measured in the same pass that applies the policy and the
    /// units ([`prepare_input`]).
    ///
    /// With `sample`, flame and fuel are read too (into `reuse`'s flame and fuel arrays when it
    /// has them) and `sample` sees the raw frame before the policy and units are applied; it may
    /// take the flame and fuel arrays (for the next sampled read), else they are dropped: the
    /// frame goes on without them either way, and the policy never sees them.
    pub fn read_measured(
        &self,
        frame: i64,
        path: &std::path::Path,
        reuse: Option<FireFrame>,
        sample: Option<&mut dyn FnMut(&mut FireFrame)>,
    ) -> Result<(FireFrame, InputMaxima)> {
        let opts = ReadOptions {
            flame_fuel: sample.is_some(),
            ..self.read_options(frame)
        };
        let mut fire = vdb::read_frame_reusing(path, &opts, reuse)?;
        if let Some(sample) = sample {
            fire.frame = frame;
            sample(&mut fire);
            fire.flame = None;
            fire.fuel = None;
        }
        self.finish_read(fire, frame, path)
    }

    /// The policy and the unit conversion of a frame just read, in one pass that also measures
    /// the maxima of the values it leaves.
    fn finish_read(
        &self,
        mut fire: FireFrame,
        frame: i64,
        path: &std::path::Path,
    ) -> Result<(FireFrame, InputMaxima)> {
        fire.frame = frame;
        let factor = velocity_factor(
            self.units.velocity_unit,
            fire.voxel_size(),
            self.fps,
            self.units.time_units_per_frame,
            self.units.velocity_scale,
        );
        let m = prepare_input(&mut fire, path, &self.policy, factor)?;
        Ok((fire, m))
    }

    /// Check the values that do not depend on the files.
    pub fn validate(&self) -> Result<()> {
        self.units.validate()?;
        for (field, v) in [
            ("temperature_scale", self.policy.temperature_scale),
            ("density_scale", self.policy.density_scale),
        ] {
            if !v.is_finite() {
                return Err(Error::param(field, format!("must be finite, got {v}")));
            }
        }
        crate::limits::FPS
            .check(self.fps)
            .map_err(|m| Error::param("fps", m))?;
        crate::limits::MAX_VOXELS
            .check(self.max_voxels)
            .map_err(|m| Error::param("max_voxels", m))?;
        Ok(())
    }
}
