//! The ember inputs that come from files (docs/physics.md, "Collisions", "Emission control"): a
//! collision SDF and an emission mask, each a `FILE.vdb[:GRID]` that is either one file (static)
//! or a frame pattern (one grid per frame, e.g. the moving solids `fireflakes scene --solids`
//! writes), and the keyframed amount.

use crate::ember::emission::Keys;
use crate::ember::grid::WorldGrid;
use crate::error::{Error, Result};
use crate::sequence::Sequence;
use crate::vdb::{read_world_grid, GridUse};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// `FILE.vdb[:GRID]`: a file or frame pattern, and optionally the grid to use.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GridSource {
    pub pattern: String,
    pub grid: Option<String>,
}

impl GridSource {
    /// Split `FILE.vdb:GRID` at the last `:` that follows a `.vdb` (so `C:\x.vdb` and paths with
    /// colons elsewhere stay whole).
    pub fn parse(s: &str) -> GridSource {
        if let Some(i) = s.rfind(':') {
            let (path, grid) = (&s[..i], &s[i + 1..]);
            if path.to_ascii_lowercase().ends_with(".vdb")
                && !grid.is_empty()
                && !grid.contains('/')
            {
                return GridSource {
                    pattern: path.into(),
                    grid: Some(grid.into()),
                };
            }
        }
        GridSource {
            pattern: s.into(),
            grid: None,
        }
    }
}

impl std::fmt::Display for GridSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.grid {
            Some(g) => write!(f, "{}:{g}", self.pattern),
            None => write!(f, "{}", self.pattern),
        }
    }
}

/// The ember inputs of a run that are not plain parameters.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EmberInputs {
    /// Collision SDF (`--collision`).
    pub collision: Option<GridSource>,
    /// Emission mask (`--emit-mask`).
    pub mask: Option<GridSource>,
    /// Keyframed amount (`--amount '1:0.05,48:0.3'`); `None`: the constant `NeuralSpec::amount`.
    pub amount: Option<Keys>,
}

/// A grid input resolved for a run: a static grid read once, or a sequence read per frame (the
/// last two grids cached, so a moving obstacle's previous frame is not read twice).
pub struct GridInput {
    usage: GridUse,
    field: &'static str,
    source: GridSource,
    seq: Sequence,
    max_voxels: u64,
    fixed: Option<Arc<WorldGrid>>,
    cache: Mutex<Vec<(i64, Arc<WorldGrid>)>>,
}

impl std::fmt::Debug for GridInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GridInput({})", self.source)
    }
}

impl GridInput {
    /// Resolve `source`; a static file is read (and checked) now. `field` names it in errors.
    pub fn open(
        source: &GridSource,
        usage: GridUse,
        field: &'static str,
        max_voxels: u64,
    ) -> Result<GridInput> {
        let seq =
            Sequence::parse(&source.pattern).map_err(|e| Error::param(field, e.to_string()))?;
        let mut g = GridInput {
            usage,
            field,
            source: source.clone(),
            seq,
            max_voxels,
            fixed: None,
            cache: Mutex::new(Vec::new()),
        };
        if g.seq.is_single() {
            g.fixed = Some(Arc::new(g.read_path(PathBuf::from(&source.pattern))?));
        }
        Ok(g)
    }

    /// Whether one grid serves every frame.
    pub fn is_static(&self) -> bool {
        self.fixed.is_some()
    }

    fn read_path(&self, path: PathBuf) -> Result<WorldGrid> {
        if !path.exists() {
            return Err(Error::param(
                self.field,
                format!("{}: no such file", path.display()),
            ));
        }
        read_world_grid(
            &path,
            self.source.grid.as_deref(),
            self.usage,
            self.max_voxels,
        )
    }

    /// The grid of `frame` (an error naming the file when a sequence frame is missing).
    pub fn at(&self, frame: i64) -> Result<Arc<WorldGrid>> {
        if let Some(g) = &self.fixed {
            return Ok(g.clone());
        }
        {
            let c = self.cache.lock().unwrap_or_else(|e| e.into_inner());
            if let Some((_, g)) = c.iter().find(|(f, _)| *f == frame) {
                return Ok(g.clone());
            }
        }
        let g = Arc::new(self.read_path(self.seq.path_for(frame))?);
        let mut c = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        c.push((frame, g.clone()));
        if c.len() > 2 {
            c.remove(0);
        }
        Ok(g)
    }

    /// The grid of `frame − 1` of a sequence if it is on disk (a moving obstacle's previous
    /// position); `None` for a static grid or a missing file.
    pub fn previous(&self, frame: i64) -> Result<Option<Arc<WorldGrid>>> {
        if self.fixed.is_some() || !self.seq.path_for(frame - 1).exists() {
            return Ok(None);
        }
        self.at(frame - 1).map(Some)
    }
}

/// The grids of one frame.
#[derive(Clone, Debug, Default)]
pub struct FrameGrids {
    pub mask: Option<Arc<WorldGrid>>,
    pub collider: Option<Arc<WorldGrid>>,
    pub collider_prev: Option<Arc<WorldGrid>>,
}

/// The resolved file inputs of a run.
#[derive(Debug, Default)]
pub struct EmberGrids {
    pub mask: Option<GridInput>,
    pub collision: Option<GridInput>,
}

impl EmberGrids {
    pub fn open(e: &EmberInputs, max_voxels: u64) -> Result<EmberGrids> {
        Ok(EmberGrids {
            mask: e
                .mask
                .as_ref()
                .map(|s| GridInput::open(s, GridUse::Mask, "emit_mask", max_voxels))
                .transpose()?,
            collision: e
                .collision
                .as_ref()
                .map(|s| GridInput::open(s, GridUse::Collision, "collision", max_voxels))
                .transpose()?,
        })
    }

    /// The grids of `frame` (the mask only when `with_collision` is false: calibration).
    pub fn frame(&self, frame: i64, with_collision: bool) -> Result<FrameGrids> {
        let mut g = FrameGrids {
            mask: self.mask.as_ref().map(|m| m.at(frame)).transpose()?,
            ..FrameGrids::default()
        };
        if with_collision {
            if let Some(c) = &self.collision {
                g.collider = Some(c.at(frame)?);
                g.collider_prev = c.previous(frame)?;
            }
        }
        Ok(g)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_sources_split_at_the_grid_name() {
        let g = GridSource::parse("col/sdf.$F4.vdb:surface");
        assert_eq!(g.pattern, "col/sdf.$F4.vdb");
        assert_eq!(g.grid.as_deref(), Some("surface"));
        assert_eq!(g.to_string(), "col/sdf.$F4.vdb:surface");
        assert_eq!(GridSource::parse("a.vdb").grid, None);
        assert_eq!(GridSource::parse("C:/x/a.vdb").pattern, "C:/x/a.vdb");
        assert_eq!(GridSource::parse("a.vdb:").grid, None);
        assert_eq!(GridSource::parse("dir:x/a.vdb").pattern, "dir:x/a.vdb");
    }
}
