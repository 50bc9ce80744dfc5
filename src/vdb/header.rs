//! An independent sanity pass over a .vdb file's header and grid descriptors, before OpenVDB sees
//! the file. OpenVDB 10 trusts the counts and offsets it reads: a truncated header made it loop
//! for minutes on a bogus metadata count, and a truncated file is only noticed (if at all) deep in
//! a grid read. This pass reads a few hundred bytes (it seeks from descriptor to descriptor) and
//! checks: magic number, format version (213..=224), every string and count against the bytes
//! left, and every grid's `gridPos ≤ blockPos ≤ endPos ≤ file length`.
//!
//! Layout (OpenVDB `Archive::readHeader`, `MetaMap::readMeta`, `GridDescriptor::read`), little
//! endian: `i64 magic (0x56444220)`, `u32 file version`, `u32 lib major`, `u32 lib minor`,
//! `u8 has grid offsets`, [`u8 compressed` for versions 220–221], uuid (36 ASCII bytes from version
//! 218, 16 bytes before), file metadata (`u32 count`, then per entry `string name`, `string type`,
//! `u32 size`, `size` bytes; a string is `u32 length` + bytes), `i32 grid count`, then per grid
//! `string unique name`, `string type`, `string instance parent` (version ≥ 216),
//! `i64 gridPos, blockPos, endPos`; the next descriptor starts at `endPos`.

use crate::bytes::{LeStream, ReadError, ReadLe};
use crate::error::{Error, Result};
use std::fs::File;
use std::path::Path;

const MAGIC: i64 = 0x5644_4220;
/// OpenVDB 10's `OPENVDB_FILE_VERSION`.
pub const MAX_VERSION: u32 = 224;
/// `OPENVDB_FILE_VERSION_ROOTNODE_MAP`: older files are not supported.
pub const MIN_VERSION: u32 = 213;

/// The file, read piecewise through the capped little-endian reader; errors name the file.
struct R<'a, S> {
    s: LeStream<S>,
    path: &'a Path,
}

impl<S: std::io::Read + std::io::Seek> R<'_, S> {
    fn bad(&self, what: &str) -> Error {
        Error::invalid(
            self.path,
            format!(
                "{what} at byte {} (file is {} bytes: truncated or corrupt)",
                self.s.position(),
                self.s.len()
            ),
        )
    }
    fn map(&self, e: ReadError) -> Error {
        match e {
            ReadError::Io { msg, .. } => Error::io(self.path, std::io::Error::other(msg)),
            e => Error::invalid(self.path, format!("{e} (file is {} bytes)", self.s.len())),
        }
    }
    fn u8(&mut self, what: &'static str) -> Result<u8> {
        self.s.u8(what).map_err(|e| self.map(e))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32> {
        self.s.u32(what).map_err(|e| self.map(e))
    }
    fn i64(&mut self, what: &'static str) -> Result<i64> {
        self.s.i64(what).map_err(|e| self.map(e))
    }
    fn skip(&mut self, n: u64, what: &'static str) -> Result<()> {
        self.s.skip(n, what).map_err(|e| self.map(e))
    }
    fn seek(&mut self, to: u64) -> Result<()> {
        self.s
            .seek_to(to, "grid descriptor")
            .map_err(|e| self.map(e))
    }
    fn string(&mut self, what: &'static str) -> Result<String> {
        let n = self.u32(what)?;
        if n > 1 << 20 {
            return Err(self.bad(&format!("{what}: string length {n} is implausible")));
        }
        self.s.need(n as u64, what).map_err(|e| self.map(e))?;
        let mut b = vec![0u8; n as usize];
        self.s.fill(&mut b, what).map_err(|e| self.map(e))?;
        Ok(String::from_utf8_lossy(&b).into_owned())
    }
    fn left(&self) -> u64 {
        self.s.remaining()
    }
}

/// One grid descriptor as found by the sanity pass.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Descriptor {
    pub name: String,
    pub grid_type: String,
    /// The grid whose tree this one shares (empty: its own tree).
    pub instance_parent: String,
    pub grid_pos: i64,
    pub block_pos: i64,
    pub end_pos: i64,
}

/// Check a file's header and descriptors; return the format version and the descriptors. The
/// file is read piecewise (the header field by field, each grid's topology at once, its leaf
/// buffers through a 64 KiB buffer): this process never maps it, so a file shortened while it is
/// read is an error here, not a `SIGBUS`.
pub fn check(path: &Path) -> Result<(u32, Vec<Descriptor>)> {
    let f = File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    check_in(path, Src::File(&f), len)
}

/// [`check`] over a read-only mapping of the file instead of reads of it: the same checks in the
/// same order with the same messages, but no byte is copied (the leaf walk touches only the few
/// bytes per leaf it checks, where the file reads copy every byte of it). For the isolated reader
/// process, which parses the file anyway: a file shortened while it is mapped makes an access past
/// its new end raise `SIGBUS`, which ends that process (reported as its crash on this file) and
/// never this one. A file that cannot be mapped (an empty file, a map refused for its size or the
/// address-space limit) is checked by [`check`]'s reads.
pub fn check_mapped(path: &Path) -> Result<(u32, Vec<Descriptor>)> {
    let f = File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    match Mapping::of(&f, len) {
        Some(m) => check_in(path, Src::Mem(m.bytes()), len),
        None => check_in(path, Src::File(&f), len),
    }
}

/// A read-only private mapping of a whole file, unmapped on drop.
struct Mapping {
    at: *mut libc::c_void,
    len: usize,
}

impl Mapping {
    fn of(f: &File, len: u64) -> Option<Mapping> {
        use std::os::fd::AsRawFd;
        let len = usize::try_from(len).ok().filter(|&n| n > 0)?;
        // SAFETY: a fresh read-only mapping of `len` bytes of an open file; the kernel picks the
        // address; nothing else refers to it until `bytes`.
        let at = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_PRIVATE,
                f.as_raw_fd(),
                0,
            )
        };
        (at != libc::MAP_FAILED).then_some(Mapping { at, len })
    }
    fn bytes(&self) -> &[u8] {
        // SAFETY: `len` readable bytes at `at` for the life of `self` (unmapped in `drop`). The
        // file's pages can change under the mapping (another writer); the pass only reads bytes,
        // every value is checked before use, and a read past a shortened file's end is a SIGBUS
        // (see `check_mapped`: only the isolated reader maps files).
        unsafe { std::slice::from_raw_parts(self.at.cast::<u8>(), self.len) }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `of`, unmapped once; no borrow of `bytes` outlives `self`.
        unsafe {
            libc::munmap(self.at, self.len);
        }
    }
}

/// Where the pass reads a file from: the file itself, or a mapping of all its bytes.
#[derive(Clone, Copy)]
enum Src<'a> {
    File(&'a File),
    Mem(&'a [u8]),
}

/// Where one walked grid's tree lies in the file (for the isolated reader's direct decoder).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GridPlan {
    pub name: String,
    pub grid_type: String,
    pub grid_pos: u64,
    /// [`tree::TreeSummary::root_at`].
    pub root_at: u64,
    pub block_pos: u64,
    pub end_pos: u64,
}

/// [`check_mapped`] over bytes the caller mapped (`file`: all of `path`'s bytes), also giving a
/// [`GridPlan`] for each grid whose leaf buffers the pass walked to the grid's end (file version
/// ≥ 222, a grid with its own tree and standard leaves).
pub fn check_bytes(path: &Path, file: &[u8]) -> Result<(u32, Vec<Descriptor>, Vec<GridPlan>)> {
    let mut plans = Vec::new();
    let (v, d) = check_in_planned(path, Src::Mem(file), file.len() as u64, Some(&mut plans))?;
    Ok((v, d, plans))
}

fn check_in(path: &Path, src: Src<'_>, len: u64) -> Result<(u32, Vec<Descriptor>)> {
    check_in_planned(path, src, len, None)
}

fn check_in_planned(
    path: &Path,
    src: Src<'_>,
    len: u64,
    mut plans: Option<&mut Vec<GridPlan>>,
) -> Result<(u32, Vec<Descriptor>)> {
    let (version, out) = match src {
        Src::File(f) => descriptors(
            R {
                s: LeStream::new(f, len),
                path,
            },
            len,
        )?,
        Src::Mem(m) => descriptors(
            R {
                s: LeStream::new(std::io::Cursor::new(m), len),
                path,
            },
            len,
        )?,
    };
    if version >= tree::MIN_WALK_VERSION {
        for d in &out {
            if d.instance_parent.is_empty() {
                let summary = tree::walk_grid(src, len, path, d)?;
                if let (Some(p), Some(t)) = (plans.as_deref_mut(), summary) {
                    if t.buffers_checked {
                        p.push(GridPlan {
                            name: d.name.clone(),
                            grid_type: d.grid_type.clone(),
                            grid_pos: d.grid_pos as u64,
                            root_at: t.root_at,
                            block_pos: d.block_pos as u64,
                            end_pos: d.end_pos as u64,
                        });
                    }
                }
            }
        }
    }
    Ok((version, out))
}

/// The header and the grid descriptors (no grid walked).
fn descriptors<S: std::io::Read + std::io::Seek>(
    mut r: R<'_, S>,
    len: u64,
) -> Result<(u32, Vec<Descriptor>)> {
    let path = r.path;
    if len < 8 {
        return Err(Error::invalid(
            path,
            format!("not a VDB file ({len} bytes)"),
        ));
    }
    let magic = r.i64("magic number")?;
    if magic != MAGIC {
        return Err(Error::invalid(
            path,
            format!("not a VDB file (magic number {magic:#x}, expected {MAGIC:#x})"),
        ));
    }
    let version = r.u32("file format version")?;
    if version > MAX_VERSION {
        return Err(Error::not_supported(
            path,
            format!(
                "file format version {version} is newer than this OpenVDB reads ({MAX_VERSION})"
            ),
        ));
    }
    if version < MIN_VERSION {
        return Err(Error::not_supported(
            path,
            format!("file format version {version} is older than {MIN_VERSION} (OpenVDB < 1.0)"),
        ));
    }
    r.skip(8, "library version")?;
    let offsets = r.u8("grid-offsets flag")?;
    if offsets > 1 {
        return Err(r.bad(&format!("grid-offsets flag is {offsets}")));
    }
    if (220..222).contains(&version) {
        r.skip(1, "compression flag")?;
    }
    let uuid_len = if version >= 218 { 36 } else { 16 };
    r.skip(uuid_len, "uuid")?;
    let nmeta = r.u32("file metadata count")?;
    // each entry needs at least 12 bytes (two empty strings and a size)
    if nmeta as u64 * 12 > r.left() {
        return Err(r.bad(&format!(
            "file metadata count {nmeta} is larger than the file"
        )));
    }
    for _ in 0..nmeta {
        let name = r.string("metadata name")?;
        let ty = r.string("metadata type")?;
        let n = r.u32("metadata size")?;
        if let Some(want) = meta_size(&ty) {
            if n as u64 != want {
                return Err(r.bad(&format!(
                    "file metadata {name:?} of type {ty} claims {n} bytes, the type has {want}"
                )));
            }
        }
        r.skip(n as u64, "metadata value")?;
    }
    let ngrids = r.u32("grid count")? as i32;
    if ngrids < 0 || ngrids as u64 * 36 > r.left() {
        return Err(r.bad(&format!("grid count {ngrids} does not fit in the file")));
    }
    let mut out = Vec::with_capacity(ngrids as usize);
    if offsets == 0 {
        return Ok((version, out));
    }
    let start = r.s.position() as i64;
    for _ in 0..ngrids {
        let name = r.string("grid name")?;
        let grid_type = r.string("grid type")?;
        let instance_parent = if version >= 216 {
            r.string("instance parent")?
        } else {
            String::new()
        };
        let grid_pos = r.i64("grid position")?;
        let block_pos = r.i64("block position")?;
        let end_pos = r.i64("end position")?;
        if !(start <= grid_pos && grid_pos <= block_pos && block_pos <= end_pos) {
            return Err(r.bad(&format!(
                "grid {name}: inconsistent offsets {grid_pos}, {block_pos}, {end_pos}"
            )));
        }
        if end_pos as u64 > len {
            return Err(Error::invalid(
                path,
                format!(
                    "grid {name} ends at byte {end_pos} but the file has {len} bytes (truncated)"
                ),
            ));
        }
        out.push(Descriptor {
            name,
            grid_type,
            instance_parent,
            grid_pos,
            block_pos,
            end_pos,
        });
        r.seek(end_pos as u64)?;
    }
    Ok((version, out))
}

/// Bytes of a metadata value of a fixed-size type (OpenVDB's `TypedMetadata<T>::readValue`
/// reads `sizeof(T)` whatever size the file claims, so a claim that differs desynchronises the
/// stream); `None` for variable-size and unknown types.
fn meta_size(ty: &str) -> Option<u64> {
    Some(match ty {
        "bool" => 1,
        "int32" | "float" => 4,
        "int64" | "double" | "vec2i" | "vec2s" => 8,
        "vec3i" | "vec3s" => 12,
        "vec2d" | "vec4i" | "vec4s" => 16,
        "vec3d" => 24,
        "vec4d" => 32,
        "mat4s" => 64,
        "mat4d" => 128,
        _ => return None,
    })
}

/// The grid walk: every count, mask, chunk size and offset of a grid's metadata, transform,
/// topology and leaf buffers checked against the bytes present, as OpenVDB 10 will read them.
mod tree {
    use super::*;
    use crate::bytes::Le;
    use std::io::{BufReader, Read, Seek, SeekFrom};

    /// Files from this version on are walked (node-mask compression, per-grid compression flags:
    /// what every OpenVDB since 2013 writes); older ones get the descriptor checks only.
    pub const MIN_WALK_VERSION: u32 = 222;

    const COMPRESS_ZIP: u32 = 0x1;
    const COMPRESS_ACTIVE_MASK: u32 = 0x2;
    const COMPRESS_BLOSC: u32 = 0x4;
    /// `NO_MASK_AND_ALL_VALS`: every value stored.
    const ALL_VALS: u8 = 6;

    /// What the walk found in one grid (for tests and the points/vec3 checks).
    #[derive(Clone, Debug, PartialEq, Eq)]
    pub struct TreeSummary {
        pub leaves: u64,
        pub root_tiles: u64,
        pub root_children: u64,
        /// File offset of the root's tile count (the child count follows).
        pub root_at: u64,
        /// The leaf buffers were walked to the grid's end (value types with standard leaves).
        pub buffers_checked: bool,
    }

    /// The tree layout a grid type names: value bytes (full, as stored in half), node log2 dims
    /// (internal levels, then the leaf), and whether leaf buffers are the standard compressed
    /// values (points and bool/mask leaves have their own formats).
    struct TreeType {
        value: u64,
        half_value: u64,
        levels: Vec<u32>,
        standard_leaves: bool,
    }

    fn tree_type(name: &str) -> Option<TreeType> {
        let rest = name.strip_prefix("Tree_")?;
        let (rest, half) = match rest.strip_suffix("_HalfFloat") {
            Some(r) => (r, true),
            None => (rest, false),
        };
        let mut parts = rest.split('_');
        let vt = parts.next()?;
        let levels: Vec<u32> = parts.map(|p| p.parse().ok()).collect::<Option<_>>()?;
        if levels.len() < 2
            || levels.iter().any(|&l| l == 0 || l > 8)
            || levels.iter().sum::<u32>() > 30
        {
            return None;
        }
        let (value, half_value, standard): (u64, u64, bool) = match vt {
            "float" => (4, 2, true),
            "double" => (8, 2, true),
            "int32" => (4, 4, true),
            "int64" => (8, 8, true),
            "vec2i" => (8, 8, true),
            "vec2s" => (8, 4, true),
            "vec2d" => (16, 4, true),
            "vec3i" => (12, 12, true),
            "vec3s" => (12, 6, true),
            "vec3d" => (24, 6, true),
            "vec4i" => (16, 16, true),
            "vec4s" => (16, 8, true),
            "vec4d" => (32, 8, true),
            "bool" => (1, 1, false),
            "ptidx32" | "ptdataidx32" => (4, 4, false),
            "ptidx64" | "ptdataidx64" => (8, 8, false),
            _ => return None,
        };
        Some(TreeType {
            value,
            half_value: if half { half_value } else { value },
            levels,
            standard_leaves: standard,
        })
    }

    /// Set bits of a node mask (the walk counts every leaf's: 4 % of the reader's instructions
    /// went to counting them byte by byte); by 64-bit words, with POPCNT where the CPU has it
    /// (this crate is built for the x86-64 baseline, which has no such instruction).
    fn popcount(mask: &[u8]) -> u64 {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("popcnt") {
            // SAFETY: the CPU has POPCNT (checked just above)
            return unsafe { popcount_popcnt(mask) };
        }
        popcount_words(mask)
    }

    /// # Safety
    /// Only on a CPU with POPCNT.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    unsafe fn popcount_popcnt(mask: &[u8]) -> u64 {
        popcount_words(mask)
    }

    #[inline(always)]
    fn popcount_words(mask: &[u8]) -> u64 {
        let mut words = mask.chunks_exact(8);
        let n: u64 = words
            .by_ref()
            .map(|w| u64::from_le_bytes(w.try_into().expect("8 bytes")).count_ones() as u64)
            .sum();
        n + words
            .remainder()
            .iter()
            .map(|b| b.count_ones() as u64)
            .sum::<u64>()
    }

    struct Topo<'a> {
        r: Le<'a>,
        base: u64,
        path: &'a Path,
        grid: &'a str,
        t: TreeType,
        compression: u32,
        /// Active values per leaf, in buffer order.
        leaf_active: Vec<u64>,
        /// The tree's active voxels (leaf voxels and the voxels of active tiles) and their
        /// bounding box (`lo > hi` while there are none), as OpenVDB's `activeVoxelCount` and
        /// `evalActiveVoxelBoundingBox` count them: what its writer stores as the grid's
        /// `file_voxel_count`, `file_bbox_min` and `file_bbox_max`.
        active: u128,
        lo: [i64; 3],
        hi: [i64; 3],
    }

    /// The statistics a grid's metadata claims (OpenVDB's writer stores them; readers that
    /// list grids without their trees, this tool's included, take the box from them).
    #[derive(Default)]
    struct Claims {
        delayed: Option<u64>,
        count: Option<i64>,
        bbox_min: Option<[i32; 3]>,
        bbox_max: Option<[i32; 3]>,
    }

    /// The box of the set bits of a leaf's value mask of `log2` voxels per axis (bit
    /// `(x << 2·log2) | (y << log2) | z`), relative to the leaf's origin; `None` for no bits.
    fn mask_extent(m: &[u8], log2: u32) -> Option<([i64; 3], [i64; 3])> {
        if log2 == 3 && m.len() == 64 {
            // one u64 word per x; a word's byte y holds the z bits
            let (mut xlo, mut xhi, mut or) = (8i64, -1i64, 0u64);
            for x in 0..8 {
                let w = u64::from_le_bytes(m[8 * x..8 * x + 8].try_into().expect("8 bytes"));
                if w != 0 {
                    xlo = xlo.min(x as i64);
                    xhi = x as i64;
                    or |= w;
                }
            }
            if or == 0 {
                return None;
            }
            let (ylo, yhi) = (or.trailing_zeros() / 8, (63 - or.leading_zeros()) / 8);
            let z = or.to_le_bytes().iter().fold(0u8, |a, &b| a | b);
            let (zlo, zhi) = (z.trailing_zeros(), 7 - z.leading_zeros());
            return Some(([xlo, ylo as i64, zlo as i64], [xhi, yhi as i64, zhi as i64]));
        }
        let mut lo = [i64::MAX; 3];
        let mut hi = [i64::MIN; 3];
        for (byte, &b) in m.iter().enumerate() {
            for bit in 0..8 {
                if b >> bit & 1 == 1 {
                    let c = local(byte as u64 * 8 + bit, log2);
                    for a in 0..3 {
                        lo[a] = lo[a].min(c[a]);
                        hi[a] = hi[a].max(c[a]);
                    }
                }
            }
        }
        (lo[0] <= hi[0]).then_some((lo, hi))
    }

    /// A node's table index as local coordinates (`offsetToLocalCoord`).
    fn local(i: u64, log2: u32) -> [i64; 3] {
        let m = (1u64 << log2) - 1;
        [
            (i >> (2 * log2)) as i64,
            ((i >> log2) & m) as i64,
            (i & m) as i64,
        ]
    }

    impl Topo<'_> {
        fn bad(&self, m: String) -> Error {
            Error::invalid(
                self.path,
                format!(
                    "grid {}: {m} at byte {} (corrupt or truncated)",
                    self.grid,
                    self.base + self.r.position()
                ),
            )
        }
        fn read(&self, e: ReadError) -> Error {
            Error::invalid(
                self.path,
                format!("grid {}: {e} (offset {} in the file)", self.grid, self.base),
            )
        }
        fn u32(&mut self, what: &'static str) -> Result<u32> {
            self.r.u32(what).map_err(|e| self.read(e))
        }
        fn take(&mut self, n: u64, what: &'static str) -> Result<&[u8]> {
            let r = &mut self.r;
            r.take(n, what)
                .map_err(|e| Error::invalid(self.path, format!("grid {}: {e}", self.grid)))
        }
        fn skip(&mut self, n: u64, what: &'static str) -> Result<()> {
            self.take(n, what).map(|_| ())
        }
        fn string(&mut self, what: &'static str) -> Result<String> {
            let n = self.u32(what)?;
            let b = self.take(n as u64, what)?.to_vec();
            Ok(String::from_utf8_lossy(&b).into_owned())
        }

        /// The voxels `lo..=hi` (`n` of them) are active.
        fn extend(&mut self, lo: [i64; 3], hi: [i64; 3], n: u128) {
            for a in 0..3 {
                self.lo[a] = self.lo[a].min(lo[a]);
                self.hi[a] = self.hi[a].max(hi[a]);
            }
            self.active = self.active.saturating_add(n);
        }

        /// `MetaMap::readMeta`; returns the delayed-load metadata's leaf count and the
        /// statistics the metadata claims.
        fn metadata(&mut self) -> Result<Claims> {
            let n = self.u32("grid metadata count")?;
            if n as u64 * 12 > self.r.remaining() {
                return Err(self.bad(format!("grid metadata count {n} is larger than the grid")));
            }
            let mut claims = Claims::default();
            for _ in 0..n {
                let name = self.string("metadata name")?;
                let ty = self.string("metadata type")?;
                let size = self.u32("metadata size")? as u64;
                if size > self.r.remaining() {
                    return Err(self.bad(format!(
                        "metadata {name:?} claims {size} bytes, {} are left in the grid",
                        self.r.remaining()
                    )));
                }
                if let Some(want) = meta_size(&ty) {
                    if size != want {
                        return Err(self.bad(format!(
                            "metadata {name:?} of type {ty} claims {size} bytes, the type has {want}"
                        )));
                    }
                }
                let at = self.r.position();
                if ty == "__delayedload" && size > 0 {
                    claims.delayed = Some(self.delayed_load(size)?);
                }
                if ty == "vec3i" && (name == "file_bbox_min" || name == "file_bbox_max") {
                    let b = self.take(12, "metadata value")?;
                    let v =
                        [0, 4, 8].map(|o| i32::from_le_bytes(b[o..o + 4].try_into().expect("4")));
                    if name == "file_bbox_min" {
                        claims.bbox_min = Some(v);
                    } else {
                        claims.bbox_max = Some(v);
                    }
                }
                if ty == "int64" && name == "file_voxel_count" {
                    let b = self.take(8, "metadata value")?;
                    claims.count = Some(i64::from_le_bytes(b.try_into().expect("8")));
                }
                let consumed = self.r.position() - at;
                self.skip(size - consumed, "metadata value")?;
            }
            Ok(claims)
        }

        /// `DelayedLoadMetadata::readValue`: u32 count, then a mask (blosc-compressed or `count`
        /// bytes) and the compressed sizes (blosc-compressed, `count` × 8 bytes, or none). Its
        /// counts drive allocations in OpenVDB (`resize(count)`, `reserve(blosc nbytes)`): they
        /// must fit the metadata's size and, later, equal the leaf count.
        fn delayed_load(&mut self, size: u64) -> Result<u64> {
            let start = self.r.position();
            let count = self.u32("delayed-load count")? as u64;
            for (what, item) in [("delayed-load mask", 1u64), ("delayed-load sizes", 8u64)] {
                let bytes = self.u32(what)? as u64;
                if item == 8 && bytes == u32::MAX as u64 {
                    break; // no compressed sizes stored
                }
                if bytes > 0 {
                    let chunk = self.take(bytes, what)?.to_vec();
                    if chunk.len() < 16 {
                        return Err(self.bad(format!("{what}: a {bytes}-byte blosc chunk")));
                    }
                    // OpenVDB reserves the chunk's uncompressed size (its blosc header) before
                    // decompressing: bounded by the entries (whose count must equal the
                    // leaves, themselves bounded by the bytes present). Writers store up to
                    // 2 × count × item (mantaflow's files: 128 bytes of sizes for 8 leaves).
                    let nbytes = u32::from_le_bytes(chunk[4..8].try_into().expect("4")) as u64;
                    if nbytes > 4 * count * item + 256 {
                        return Err(self.bad(format!(
                            "{what}: blosc chunk of {nbytes} uncompressed bytes for {count} entries"
                        )));
                    }
                } else {
                    self.skip(count * item, what)?;
                }
            }
            // OpenVDB skips unknown trailing bytes (forward compatibility); it never reads
            // more than the metadata's size
            if self.r.position() - start > size {
                return Err(self.bad(format!(
                    "delayed-load metadata needs {} bytes, its size says {size}",
                    self.r.position() - start
                )));
            }
            Ok(count)
        }

        /// `math::Transform::read` (file version ≥ 219): the map's type name, then its values.
        fn transform(&mut self, depth: u32) -> Result<()> {
            let ty = self.string("transform type")?;
            let bytes = match ty.as_str() {
                "AffineMap" | "UnitaryMap" => 128,
                "ScaleMap" | "UniformScaleMap" => 120,
                "ScaleTranslateMap" | "UniformScaleTranslateMap" => 144,
                "TranslationMap" => 24,
                "NonlinearFrustumMap" if depth == 0 => {
                    self.skip(48 + 16, "frustum map")?;
                    return self.transform(1);
                }
                _ => return Err(self.bad(format!("unknown transform map type {ty:?}"))),
            };
            self.skip(bytes, "transform values")
        }

        /// `io::readCompressedValues` for `dest` values selected by a mask with `active` bits.
        fn compressed_values(&mut self, dest: u64, active: u64) -> Result<()> {
            let meta = self.take(1, "value compression flag")?[0];
            if meta > ALL_VALS {
                return Err(self.bad(format!("value compression flag {meta} (0..=6)")));
            }
            if matches!(meta, 2 | 4 | 5) {
                self.skip(self.t.value, "inactive value")?;
                if meta == 5 {
                    self.skip(self.t.value, "second inactive value")?;
                }
            }
            if matches!(meta, 3..=5) {
                self.skip(dest / 8, "selection mask")?;
            }
            let count = if self.compression & COMPRESS_ACTIVE_MASK != 0 && meta != ALL_VALS {
                active
            } else {
                dest
            };
            let half = self.t.half_value != self.t.value;
            if half && count == 0 {
                return Ok(()); // HalfReader reads nothing for no values
            }
            let bytes = count * self.t.half_value;
            let comp = self.compression;
            let r = &mut self.r;
            chunk(comp, bytes, |n| r.take(n, "value chunk").map(head), |e| e)
                .map_err(|m| self.bad(m))
        }

        /// An internal node of `levels[0]` (children of `levels[1..]`), or a leaf when
        /// `levels` has one entry.
        fn node(&mut self, levels: &[u32], origin: [i64; 3]) -> Result<()> {
            let log2 = levels[0];
            let n = 1u64 << (3 * log2);
            if levels.len() == 1 {
                let m = self.take(n / 8, "leaf value mask")?;
                let a = popcount(m);
                let ext = if a > 0 { mask_extent(m, log2) } else { None };
                self.leaf_active.push(a);
                if let Some((lo, hi)) = ext {
                    let at = |c: [i64; 3]| [0, 1, 2].map(|k| origin[k] + c[k]);
                    self.extend(at(lo), at(hi), a as u128);
                }
                return Ok(());
            }
            // children and tiles of this node cover 2^shift voxels per axis
            let shift: u32 = levels[1..].iter().sum();
            let child = self.take(n / 8, "child mask")?.to_vec();
            let value = self.take(n / 8, "value mask")?;
            let active = popcount(value);
            // the active tiles (a value bit without a child bit), gathered while `value`
            // borrows the reader and added in one `extend`
            let (mut lo, mut hi, mut tiles) = ([i64::MAX; 3], [i64::MIN; 3], 0u128);
            for (w, (v, c)) in value.chunks_exact(8).zip(child.chunks_exact(8)).enumerate() {
                let v = u64::from_le_bytes(v.try_into().expect("8"));
                let c = u64::from_le_bytes(c.try_into().expect("8"));
                let mut t = v & !c;
                while t != 0 {
                    let l = local(w as u64 * 64 + t.trailing_zeros() as u64, log2);
                    for k in 0..3 {
                        lo[k] = lo[k].min(origin[k] + (l[k] << shift));
                        hi[k] = hi[k].max(origin[k] + (l[k] << shift) + (1i64 << shift) - 1);
                    }
                    tiles += 1;
                    t &= t - 1;
                }
            }
            if tiles > 0 {
                self.extend(lo, hi, tiles << (3 * shift));
            }
            self.compressed_values(n, active)?;
            // each child needs at least its own masks: a mask claiming more children than the
            // bytes left is refused before the recursion
            let kids = popcount(&child);
            let least = 1u64 << (3 * levels[1]) >> 3;
            if kids.saturating_mul(least) > self.r.remaining() {
                return Err(self.bad(format!(
                    "{kids} child nodes cannot fit in the {} bytes left",
                    self.r.remaining()
                )));
            }
            for (byte, b) in child.iter().enumerate() {
                for bit in 0..8 {
                    if b >> bit & 1 == 1 {
                        let l = local(byte as u64 * 8 + bit, log2);
                        let o = [0, 1, 2].map(|k| origin[k] + (l[k] << shift));
                        self.node(&levels[1..], o)?;
                    }
                }
            }
            Ok(())
        }

        fn root(&mut self) -> Result<(u64, u64, u64)> {
            let bytes = self.t.value;
            self.skip(bytes, "background value")?;
            let root_at = self.base + self.r.position();
            let tiles = self.u32("root tile count")? as u64;
            let children = self.u32("root child count")? as u64;
            let tile = 12 + bytes + 1;
            let least_child = 12 + 2 * ((1u64 << (3 * self.t.levels[0])) / 8) + 1;
            let need = tiles
                .saturating_mul(tile)
                .saturating_add(children.saturating_mul(least_child));
            if need > self.r.remaining() {
                return Err(self.bad(format!(
                    "root claims {tiles} tiles and {children} children ({need} bytes at least); \
                     {} bytes are left before the grid's data",
                    self.r.remaining()
                )));
            }
            let dim: i64 = 1 << self.t.levels.iter().sum::<u32>();
            let mut origins: Vec<[i32; 3]> = Vec::new();
            let coord = |b: &[u8]| -> [i32; 3] {
                [0, 4, 8].map(|o| i32::from_le_bytes(b[o..o + 4].try_into().expect("4")))
            };
            for _ in 0..tiles {
                let b = self.take(tile, "root tile")?;
                let o = coord(b);
                let active = b[tile as usize - 1];
                if active > 1 {
                    return Err(self.bad(format!("root tile active flag {active}")));
                }
                if active == 1 {
                    let lo = o.map(|c| c as i64);
                    self.extend(lo, lo.map(|c| c + dim - 1), (dim as u128).pow(3));
                }
                origins.push(o);
            }
            let levels = self.t.levels.clone();
            let mut last: Option<[i32; 3]> = None;
            for _ in 0..children {
                let b = self.take(12, "root child origin")?;
                let o = coord(b);
                // OpenVDB writes the children of its sorted table, in order
                if last.is_some_and(|l| l >= o) {
                    return Err(self.bad(format!(
                        "root child at {o:?} out of order (after {:?})",
                        last.expect("checked")
                    )));
                }
                last = Some(o);
                origins.push(o);
                self.node(&levels, o.map(|c| c as i64))?;
            }
            for o in &origins {
                if o.iter().any(|&c| (c as i64).rem_euclid(dim) != 0) {
                    return Err(self.bad(format!(
                        "root node at {o:?} is not aligned to the {dim}-voxel root grid"
                    )));
                }
            }
            origins.sort_unstable();
            if origins.windows(2).any(|w| w[0] == w[1]) {
                return Err(self.bad("two root nodes at the same origin".into()));
            }
            Ok((tiles, children, root_at))
        }
    }

    /// One value chunk (`io::readData`): blosc or zip chunks start with an i64 size — negative
    /// for `-size` raw bytes, which must be exactly `bytes` (OpenVDB 10 reads a raw chunk of the
    /// stored size before comparing: a heap overflow), positive for a compressed chunk (blosc:
    /// its header's uncompressed size must be `bytes`, its compressed size the chunk's);
    /// uncompressed grids store `bytes` raw. `take(n)` consumes the next `n` bytes and gives their
    /// first `min(n, 16)` (the rest of the 16 zero): the chunk's size and a blosc header are all
    /// it looks at.
    fn chunk<E>(
        compression: u32,
        bytes: u64,
        mut take: impl FnMut(u64) -> std::result::Result<[u8; 16], E>,
        err: impl Fn(E) -> E,
    ) -> std::result::Result<(), String>
    where
        E: std::fmt::Display,
    {
        let msg = |e: E| err(e).to_string();
        if compression & (COMPRESS_BLOSC | COMPRESS_ZIP) == 0 {
            take(bytes).map_err(msg)?;
            return Ok(());
        }
        let size = take(8).map_err(msg)?;
        let n = i64::from_le_bytes(size[..8].try_into().expect("8"));
        if n <= 0 {
            let raw = n.unsigned_abs();
            if raw != bytes {
                return Err(format!(
                    "a raw chunk of {raw} bytes where {bytes} are expected"
                ));
            }
            take(raw).map_err(msg)?;
            return Ok(());
        }
        let n = n as u64;
        if compression & COMPRESS_BLOSC != 0 {
            let c = take(n).map_err(msg)?;
            if n < 16 {
                return Err(format!("a {n}-byte blosc chunk (the header alone is 16)"));
            }
            let nbytes = u32::from_le_bytes(c[4..8].try_into().expect("4")) as u64;
            let cbytes = u32::from_le_bytes(c[12..16].try_into().expect("4")) as u64;
            if nbytes != bytes || cbytes != n {
                return Err(format!(
                    "blosc chunk of {n} bytes says {cbytes} compressed / {nbytes} uncompressed; \
                     {bytes} uncompressed bytes are expected"
                ));
            }
        } else {
            take(n).map_err(msg)?;
        }
        Ok(())
    }

    /// The first `min(n, 16)` of `b`'s bytes, the rest zero (fixed-size copies: no `memcpy`
    /// call per leaf field).
    fn head(b: &[u8]) -> [u8; 16] {
        let mut h = [0u8; 16];
        if let Some(b16) = b.first_chunk::<16>() {
            h = *b16;
        } else if let Some(b8) = b.first_chunk::<8>() {
            h[..8].copy_from_slice(b8);
            for (d, s) in h[8..].iter_mut().zip(&b[8..]) {
                *d = *s;
            }
        } else {
            for (d, s) in h.iter_mut().zip(b) {
                *d = *s;
            }
        }
        h
    }

    /// The leaf buffers (`LeafNode::readBuffers` for every leaf, in order), read in order from
    /// `pos` to the grid's `end`: masks and values are skipped, only flags, chunk sizes and blosc
    /// headers are looked at (nothing allocated per leaf).
    struct Data<'a> {
        src: DataSrc<'a>,
        pos: u64,
        end: u64,
    }

    enum DataSrc<'a> {
        /// The file through a 64 KiB buffer (skips within it are free; further ones seek).
        File(BufReader<&'a File>),
        /// A mapping of the whole file: a skip is an addition, and only the bytes looked at are
        /// touched.
        Mem(&'a [u8]),
    }

    impl Data<'_> {
        /// Consume the next `n` bytes; their first `min(n, 16)`.
        fn take(&mut self, n: u64, what: &'static str) -> std::result::Result<[u8; 16], String> {
            if n > self.end - self.pos {
                return Err(format!(
                    "{what}: {n} bytes needed at byte {} but the grid ends at {}",
                    self.pos, self.end
                ));
            }
            let k = n.min(16) as usize;
            let h = match &mut self.src {
                DataSrc::File(r) => {
                    let mut h = [0u8; 16];
                    r.read_exact(&mut h[..k]).map_err(|e| e.to_string())?;
                    if n > k as u64 {
                        r.seek_relative((n - k as u64) as i64)
                            .map_err(|e| e.to_string())?;
                    }
                    h
                }
                // `end` ≤ the mapping's length (the descriptors were checked against it)
                DataSrc::Mem(m) => head(&m[self.pos as usize..(self.pos + n) as usize]),
            };
            self.pos += n;
            Ok(h)
        }
    }

    /// The grid's statistics metadata against its walked tree (every tree type the walk reads:
    /// value, mask and points grids alike count the active voxels of their leaf masks and
    /// tiles). The listing takes a grid's active box and count from
    /// `file_bbox_min` / `file_bbox_max` / `file_voxel_count` without reading the tree (as
    /// OpenVDB's `readAllGridMetadata` readers do), and a run sizes the fire's box from that
    /// box: a box that does not match the tree would crop the fire or pad it with a plausible
    /// but wrong frame, and a box with its minimum above its maximum is no box. OpenVDB's writer
    /// stores exactly the tree's values (or none, when its statistics are off: then the listing
    /// reads the tree), so any difference is an edited or damaged file, or a writer that copied
    /// another grid's statistics: refused, naming both. A count of 0 leaves the box unchecked
    /// (OpenVDB stores an inverted box for an empty grid).
    fn statistics_match(w: &Topo<'_>, c: &Claims, path: &Path, grid: &str) -> Result<()> {
        // only what the listing trusts: the count and both corners (else it reads the tree)
        let (Some(count), Some(a), Some(b)) = (c.count, c.bbox_min, c.bbox_max) else {
            return Ok(());
        };
        let count_ok = count >= 0 && count as u128 == w.active;
        let box_ok = count == 0 || (0..3).all(|k| a[k] as i64 == w.lo[k] && b[k] as i64 == w.hi[k]);
        if count_ok && box_ok {
            return Ok(());
        }
        let tree = if w.active == 0 {
            "no active voxels".to_string()
        } else {
            format!("{} active voxels in {:?}..{:?}", w.active, w.lo, w.hi)
        };
        Err(Error::invalid(
            path,
            format!(
                "grid {grid}: its statistics metadata (file_voxel_count {count}, file_bbox_min \
                 {a:?}, file_bbox_max {b:?}) do not match its tree ({tree}): the file was edited \
                 or damaged, or written by a program that did not update them; re-save it with \
                 OpenVDB (which recomputes them) or remove those metadata entries"
            ),
        ))
    }

    /// Walk grid `d` (a file version ≥ [`MIN_WALK_VERSION`], grid offsets present).
    pub(super) fn walk_grid(
        src: Src<'_>,
        len: u64,
        path: &Path,
        d: &Descriptor,
    ) -> Result<Option<TreeSummary>> {
        let Some(t) = tree_type(&d.grid_type) else {
            return Ok(None); // an unknown value type: OpenVDB refuses it by name
        };
        let (gp, bp, ep) = (d.grid_pos as u64, d.block_pos as u64, d.end_pos as u64);
        let io = |e: std::io::Error| Error::io(path, e);
        let read;
        let topo: &[u8] = match src {
            Src::File(f) => {
                use std::os::unix::fs::FileExt;
                let mut b = crate::bytes::try_zeroed::<u8>((bp - gp) as usize, "grid topology")
                    .map_err(|e| Error::invalid(path, format!("grid {}: {e}", d.name)))?;
                f.read_exact_at(&mut b, gp).map_err(io)?;
                read = b;
                &read
            }
            // gp ≤ bp ≤ ep ≤ the mapping's length (the descriptor checks)
            Src::Mem(m) => &m[gp as usize..bp as usize],
        };
        let standard = t.standard_leaves;
        let mut w = Topo {
            r: Le::new(topo),
            base: gp,
            path,
            grid: &d.name,
            t,
            compression: 0,
            leaf_active: Vec::new(),
            active: 0,
            lo: [i64::MAX; 3],
            hi: [i64::MIN; 3],
        };
        let c = w.u32("grid compression flags")?;
        if c & !(COMPRESS_ZIP | COMPRESS_ACTIVE_MASK | COMPRESS_BLOSC) != 0 {
            return Err(w.bad(format!("unknown compression flags {c:#x}")));
        }
        w.compression = c;
        let claims = w.metadata()?;
        let delayed = claims.delayed;
        w.transform(0)?;
        let buffers = w.u32("tree buffer count")?;
        if buffers != 1 {
            return Err(w.bad(format!("tree buffer count {buffers} (OpenVDB writes 1)")));
        }
        let (tiles, children, root_at) = w.root()?;
        if w.r.remaining() != 0 {
            return Err(Error::invalid(
                path,
                format!(
                    "grid {}: the topology ends at byte {} but the data starts at byte {bp}: the \
                     stored tree does not match its type {}",
                    d.name,
                    gp + w.r.position(),
                    d.grid_type
                ),
            ));
        }
        let leaves = w.leaf_active.len() as u64;
        if let Some(count) = delayed {
            if count != leaves {
                return Err(Error::invalid(
                    path,
                    format!(
                        "grid {}: delayed-load metadata for {count} leaves, the tree has {leaves}",
                        d.name
                    ),
                ));
            }
        }
        statistics_match(&w, &claims, path, &d.name)?;
        let mut summary = TreeSummary {
            leaves,
            root_tiles: tiles,
            root_children: children,
            root_at,
            buffers_checked: false,
        };
        if !standard {
            return Ok(Some(summary));
        }
        let leaf_values = 1u64 << (3 * w.t.levels.last().copied().expect("levels"));
        let (value, half_value, compression) = (w.t.value, w.t.half_value, w.compression);
        let leaf_active = std::mem::take(&mut w.leaf_active);
        drop(w);
        let mut data = Data {
            src: match src {
                Src::File(mut f) => {
                    f.seek(SeekFrom::Start(bp)).map_err(io)?;
                    DataSrc::File(BufReader::with_capacity(1 << 16, f))
                }
                Src::Mem(m) => DataSrc::Mem(m),
            },
            pos: bp,
            end: ep.min(len),
        };
        let bad = |pos: u64, m: String| {
            Error::invalid(
                path,
                format!(
                    "grid {}: leaf data at byte {pos}: {m} (corrupt or truncated)",
                    d.name
                ),
            )
        };
        for (k, &active) in leaf_active.iter().enumerate() {
            let at = data.pos;
            data.take(leaf_values / 8, "leaf mask")
                .map_err(|m| bad(at, m))?;
            let meta = data
                .take(1, "value compression flag")
                .map_err(|m| bad(at, m))?[0];
            if meta > ALL_VALS {
                return Err(bad(at, format!("leaf {k}: value compression flag {meta}")));
            }
            if matches!(meta, 2 | 4 | 5) {
                data.take(value * if meta == 5 { 2 } else { 1 }, "inactive values")
                    .map_err(|m| bad(at, m))?;
            }
            if matches!(meta, 3..=5) {
                data.take(leaf_values / 8, "selection mask")
                    .map_err(|m| bad(at, m))?;
            }
            let count = if compression & COMPRESS_ACTIVE_MASK != 0 && meta != ALL_VALS {
                active
            } else {
                leaf_values
            };
            if half_value != value && count == 0 {
                continue;
            }
            let pos = data.pos;
            chunk(
                compression,
                count * half_value,
                |n| data.take(n, "value chunk"),
                |e| e,
            )
            .map_err(|m| bad(pos, format!("leaf {k}: {m}")))?;
        }
        if data.pos != ep {
            return Err(Error::invalid(
                path,
                format!(
                    "grid {}: its {} leaves end at byte {} but the grid ends at byte {ep}: the \
                     stored data does not match the type {}",
                    d.name,
                    leaf_active.len(),
                    data.pos,
                    d.grid_type
                ),
            ));
        }
        summary.buffers_checked = true;
        Ok(Some(summary))
    }
}

#[cfg(test)]
mod tests {
    use super::tree::{walk_grid, TreeSummary};
    use super::*;

    #[test]
    fn real_file_descriptors_cover_the_file() {
        let p =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/valid/mantaflow/fire_0001.vdb");
        let (v, d) = both(&p).unwrap();
        assert_eq!(v, 224);
        let names: Vec<_> = d.iter().map(|d| d.name.as_str()).collect();
        assert_eq!(names, ["density", "flame", "fuel", "heat", "vel"]);
        assert_eq!(d[4].grid_type, "Tree_vec3s_5_4_3_HalfFloat");
        let len = std::fs::metadata(&p).unwrap().len();
        assert_eq!(d.last().unwrap().end_pos as u64, len);
        for w in d.windows(2) {
            // the next descriptor starts where the previous grid ends
            assert!(w[0].end_pos < w[1].grid_pos);
        }
    }

    fn mantaflow() -> (std::path::PathBuf, Vec<u8>) {
        let p =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/valid/mantaflow/fire_0001.vdb");
        let d = std::fs::read(&p).unwrap();
        (p, d)
    }

    fn walk_all(p: &Path) -> Result<Vec<TreeSummary>> {
        let (_, ds) = check(p)?;
        let f = File::open(p).unwrap();
        let len = f.metadata().unwrap().len();
        let m = Mapping::of(&f, len).unwrap();
        let read: Vec<_> = ds
            .iter()
            .map(|d| walk_grid(Src::File(&f), len, p, d).unwrap().unwrap())
            .collect();
        let mapped: Vec<_> = ds
            .iter()
            .map(|d| walk_grid(Src::Mem(m.bytes()), len, p, d).unwrap().unwrap())
            .collect();
        assert_eq!(read, mapped);
        Ok(read)
    }

    /// [`check`] and [`check_mapped`] on `p`: the same result, or the same error (kind and
    /// message); that result.
    fn both(p: &Path) -> Result<(u32, Vec<Descriptor>)> {
        let a = check(p);
        let b = check_mapped(p);
        match (&a, &b) {
            (Ok(x), Ok(y)) => assert_eq!(x, y),
            (Err(x), Err(y)) => {
                assert_eq!(x.to_string(), y.to_string());
                assert_eq!(std::mem::discriminant(x), std::mem::discriminant(y), "{x}");
            }
            _ => panic!("{}: read {a:?}, mapped {b:?}", p.display()),
        }
        a
    }

    #[test]
    fn the_walk_covers_every_byte_of_a_real_file() {
        let (p, _) = mantaflow();
        let s = walk_all(&p).unwrap();
        assert_eq!(s.len(), 5);
        for t in &s {
            // every leaf buffer walked to the grid's end
            assert!(t.buffers_checked && t.leaves > 0, "{t:?}");
            assert_eq!(t.root_tiles, 0);
            assert_eq!(t.root_children, 1);
        }
    }

    fn edited(
        data: &[u8],
        f: impl FnOnce(&mut Vec<u8>),
    ) -> (tempfile::TempDir, std::path::PathBuf) {
        let mut v = data.to_vec();
        f(&mut v);
        let dir = tempfile::tempdir().unwrap();
        let q = dir.path().join("e.vdb");
        std::fs::write(&q, &v).unwrap();
        (dir, q)
    }

    /// A grid's statistics metadata (what the listing sizes the fire's box from) must be its
    /// tree's: every OpenVDB-written file of the suite passes (the direct decoder's cases have
    /// tiles at both internal levels and the root, active and inactive, and empty grids), and an
    /// edited count or corner is refused, naming the grid, the claim and the tree's values.
    #[test]
    fn statistics_that_are_not_the_trees_are_refused() {
        let (p, data) = mantaflow();
        both(&p).unwrap();
        let at = |key: &[u8], nth: usize| {
            data.windows(key.len())
                .enumerate()
                .filter(|(_, w)| *w == key)
                .nth(nth)
                .map(|(i, _)| i)
                .unwrap()
        };
        // name, then the type's u32 length and name, then the u32 size: the value
        let value = |key: &[u8], ty: &str, nth: usize| at(key, nth) + key.len() + 4 + ty.len() + 4;
        let grids = data.windows(13).filter(|w| *w == b"file_bbox_max").count();
        assert!(grids >= 4, "{grids}");
        let i32_at = |o: usize| i32::from_le_bytes(data[o..o + 4].try_into().unwrap());
        type Edit<'a> = Box<dyn Fn(&mut Vec<u8>) + 'a>;
        let cases: Vec<(&str, Edit, &str)> = vec![
            (
                "max x one voxel short (a plausible, cropped box)",
                Box::new(|v: &mut Vec<u8>| {
                    let o = value(b"file_bbox_max", "vec3i", 1);
                    v[o..o + 4].copy_from_slice(&(i32_at(o) - 1).to_le_bytes());
                }),
                "file_bbox_max [",
            ),
            (
                "min z above max z",
                Box::new(|v: &mut Vec<u8>| {
                    let o = value(b"file_bbox_min", "vec3i", 2) + 8;
                    v[o..o + 4].copy_from_slice(&i32::MAX.to_le_bytes());
                }),
                "2147483647]",
            ),
            (
                "one active voxel more",
                Box::new(|v: &mut Vec<u8>| {
                    let o = value(b"file_voxel_count", "int64", 0);
                    let n = i64::from_le_bytes(v[o..o + 8].try_into().unwrap());
                    v[o..o + 8].copy_from_slice(&(n + 1).to_le_bytes());
                }),
                "file_voxel_count ",
            ),
        ];
        for (what, edit, claim) in cases {
            let (_d, q) = edited(&data, |v| edit(v));
            let e = both(&q).unwrap_err();
            let m = e.to_string();
            assert!(matches!(e, Error::Invalid { .. }), "{what}: {m}");
            assert!(
                m.contains("statistics metadata")
                    && m.contains(claim)
                    && m.contains("active voxels in [")
                    && m.contains("re-save it with OpenVDB"),
                "{what}: {m}"
            );
        }
    }

    #[test]
    fn lying_trees_are_refused_before_openvdb_reads_them() {
        let (p, data) = mantaflow();
        let (_, ds) = check(&p).unwrap();
        let s = walk_all(&p).unwrap();
        let vel = ds.iter().position(|d| d.name == "vel").unwrap();
        // a vec3s tree labelled vec3d (OpenVDB reads it as an empty tree: zero velocity)
        let at = data
            .windows(26)
            .position(|w| w == b"Tree_vec3s_5_4_3_HalfFloat")
            .unwrap();
        let (_d1, q) = edited(&data, |v| v[at + 9] = b'd');
        let e = both(&q).unwrap_err().to_string();
        assert!(
            e.contains("grid vel") && e.contains("does not match its type Tree_vec3d"),
            "{e}"
        );
        // a root tile count of 0xffffffff (OpenVDB read it for 60 s)
        let root = s[vel].root_at as usize;
        let (_d2, q) = edited(&data, |v| {
            v[root..root + 4].copy_from_slice(&u32::MAX.to_le_bytes())
        });
        let t = std::time::Instant::now();
        let e = both(&q).unwrap_err().to_string();
        assert!(e.contains("root claims 4294967295 tiles"), "{e}");
        assert!(t.elapsed().as_secs() < 5);
        // a child count the bytes cannot hold
        let (_d3, q) = edited(&data, |v| {
            v[root + 4..root + 8].copy_from_slice(&1000u32.to_le_bytes())
        });
        assert!(both(&q).unwrap_err().to_string().contains("1000 children"));
        // a grid metadata entry claiming a gigabyte
        let d0 = &ds[0];
        let meta_count_at = d0.grid_pos as usize + 4;
        let mut le = crate::bytes::Le::new(&data[meta_count_at + 4..]);
        let n = le.u32("n").unwrap() as usize;
        let name_len = n;
        let ty_at = meta_count_at + 4 + 4 + name_len;
        let ty_len = u32::from_le_bytes(data[ty_at..ty_at + 4].try_into().unwrap()) as usize;
        let size_at = ty_at + 4 + ty_len;
        let (_d4, q) = edited(&data, |v| {
            v[size_at..size_at + 4].copy_from_slice(&(1u32 << 30).to_le_bytes())
        });
        let e = both(&q).unwrap_err().to_string();
        assert!(e.contains("claims 1073741824 bytes"), "{e}");
        // a leaf chunk size changed: found by the data walk
        let (_d5, q) = edited(&data, |v| {
            let bp = ds[vel].block_pos as usize;
            // leaf mask (64 bytes), flag byte, then the chunk's i64 size
            let o = bp + 64 + 1;
            let n = i64::from_le_bytes(v[o..o + 8].try_into().unwrap());
            v[o..o + 8].copy_from_slice(&(n + 1).to_le_bytes());
        });
        let e = both(&q).unwrap_err().to_string();
        assert!(
            e.contains("grid vel") && (e.contains("leaf") || e.contains("does not match")),
            "{e}"
        );
    }

    /// The mapped pass (the isolated reader's) refuses exactly what the file reads refuse, with
    /// the same message: every byte of the header and descriptors and a stride through the
    /// topology and leaf data flipped, and the file cut at the same places.
    #[test]
    fn the_mapped_pass_gives_the_same_verdicts_as_the_reads() {
        let (p, data) = mantaflow();
        let (_, ds) = check(&p).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let q = dir.path().join("m.vdb");
        let first = ds[0].grid_pos as usize;
        let mut at: Vec<usize> = (0..first + 64).collect();
        at.extend((first + 64..data.len()).step_by(97));
        let (mut refused, mut kinds) = (0, std::collections::HashSet::new());
        for &k in &at {
            for flip in [0xffu8, 0x01] {
                let mut v = data.clone();
                v[k] ^= flip;
                std::fs::write(&q, &v).unwrap();
                if let Err(e) = both(&q) {
                    refused += 1;
                    kinds.insert(std::mem::discriminant(&e));
                }
            }
            std::fs::write(&q, &data[..k.max(1)]).unwrap();
            assert!(both(&q).is_err(), "cut at {k}");
        }
        // the mutations reach the walk's refusals, not only the header's
        assert!(refused > at.len() / 2, "{refused} of {}", 2 * at.len());
        assert!(kinds.len() >= 2, "{kinds:?}");
    }

    #[test]
    fn truncation_and_bad_headers_are_named() {
        let p =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/valid/mantaflow/fire_0001.vdb");
        let data = std::fs::read(&p).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let q = dir.path().join("t.vdb");
        for cut in [
            0,
            7,
            8,
            12,
            30,
            60,
            64,
            100,
            200,
            data.len() / 2,
            data.len() - 1,
        ] {
            std::fs::write(&q, &data[..cut]).unwrap();
            let e = both(&q).unwrap_err();
            assert!(matches!(e, Error::Invalid { .. }), "cut {cut}: {e}");
        }
        let mut v = data.clone();
        v[8..12].copy_from_slice(&9999u32.to_le_bytes());
        std::fs::write(&q, &v).unwrap();
        assert!(matches!(both(&q).unwrap_err(), Error::NotSupported { .. }));
    }
}
