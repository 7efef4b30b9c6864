//! 3D Tiles 1.1 output (SPEC section 9): `tileset.json` and a folder of glTF `POINTS` tiles, so
//! CesiumJS and other 3D Tiles viewers stream a baked scan instead of loading it whole.
//!
//! **The tree.** An octree over the points with additive refinement (`refine: "ADD"` at the
//! root, inherited below): a node of more than [`TileOptions::tile_points`] points keeps a
//! subsample, the first point (in input order) of each occupied cell of a [`GRID`]^3 grid over
//! its cube, and hands the rest to its eight children; a node of at most that many points is a
//! leaf and keeps them all. Drawing a node and its ancestors thus shows every point exactly once
//! per path, and the union of all tiles is the whole baked cloud. A node's `geometricError` is
//! the edge of its grid cell (the spacing of its subsample, halving at each level), a leaf's is
//! 0. Each `boundingVolume` is the axis-aligned box of the points of the node's whole subtree,
//! grown on every axis by one quantization step of the root (so that no box is flat and every
//! dequantized point lies inside), which keeps each child's box inside its parent's.
//!
//! **Axes.** glTF content is Y up and 3D Tiles is Z up: a viewer turns each tile's glTF by +90
//! degrees about X, (x, y, z) -> (x, -z, y), before the tile's transforms. A Y-up input (glTF's
//! convention) is written as it is, so that turn stands it upright; a Z-up input (LAS, LAZ,
//! E57, `--up z`: [`PointAsset::up`]) is written turned the other way, (x, y, z) -> (x, z, -y),
//! so that after the viewer's turn it is exactly the input's coordinates again. Boxes and the
//! root's `transform` are in the tileset's Z-up frame. The root's `transform` is a translation
//! by the asset's origin (in f64), so the f32 positions stay small and keep their precision,
//! as the `.glb`'s node translation does.
//!
//! **Tiles.** Each tile is a `.glb` with one `POINTS` primitive: `POSITION` quantized to 16 bits
//! over the tile's own points (`KHR_mesh_quantization`: normalized unsigned short, dequantized
//! by the node's translation and uniform scale, so normals need no correction), `NORMAL`
//! (normalized signed bytes, also `KHR_mesh_quantization`), `COLOR_0` (VEC4 normalized
//! unsigned short), `_AO` (float, as the `.glb` writer) and, with `bent_normals`,
//! `_BENT_NORMAL`, with the unlit material. The report goes once into the tileset's
//! `asset.extras.aobake`, not into every tile.
//!
//! **Writing.** Tiles go into a new folder with a random name (`tiles-XXXXXXXX/`) beside
//! `tileset.json`; then `tileset.json` is written atomically, and only then is the tiles folder
//! the previous `tileset.json` named deleted. A failure before that deletes the new folder: a
//! reader sees the old tileset or the whole new one, never a part.

use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use glam::{DVec3, Vec3, Vec4};
use rayon::prelude::*;
use serde_json::{json, Value};

use super::gltf_out::{self, ARRAY_BUFFER, FLOAT, GENERATOR, POINTS, UNLIT};
use crate::io::{IoError, PointAsset};
use crate::scene::UpAxis;

/// Most points of a leaf tile: large enough that a tile is worth a request, small enough that
/// a viewer fetches detail where it looks rather than the whole scan.
pub const TILE_POINTS: usize = 50_000;

/// Cells per axis of the grid over a node's cube from which the node keeps one point per cell:
/// a surface through the cube keeps some 10^4 points, a few times fewer than a leaf holds.
pub const GRID: u32 = 128;

/// Levels below the root past which a node is a leaf whatever it holds: at 2^-21 of the root's
/// edge, cells reach the precision of the f32 positions, and only coincident points remain to
/// split (a million copies of one point would otherwise go a million levels deep).
const MAX_DEPTH: usize = 21;

/// Largest value of a normalized unsigned short.
const Q: f64 = 65535.0;

const UNSIGNED_SHORT: u32 = 5123;
const BYTE: u32 = 5120;
/// Largest value of a normalized signed byte.
const I8_MAX: f32 = 127.0;
const QUANTIZATION: &str = "KHR_mesh_quantization";

/// The prefix of a tiles folder's name; 8 lowercase hex digits follow it.
const FOLDER_PREFIX: &str = "tiles-";

/// How the tree is cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileOptions {
    /// Most points of a leaf ([`TILE_POINTS`] unless a test wants a deeper tree).
    pub tile_points: usize,
}

impl Default for TileOptions {
    fn default() -> TileOptions {
        TileOptions {
            tile_points: TILE_POINTS,
        }
    }
}

/// Why a tileset could not be written.
#[derive(Debug, thiserror::Error)]
pub enum TilesError {
    #[error("3D Tiles output: tile_points must be at least 1")]
    TilePoints,
    #[error("3D Tiles output: cannot create the tiles folder {path}: {source}")]
    Folder {
        path: String,
        source: std::io::Error,
    },
    #[error("3D Tiles output: cannot write the tile {path}: {source}")]
    Tile {
        path: String,
        source: std::io::Error,
    },
    #[error("3D Tiles output: {0}")]
    Json(String),
}

/// What one call wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Written {
    /// The new tiles folder (beside `tileset.json`).
    pub folder: PathBuf,
    pub tiles: usize,
    /// Bytes of all the tiles and `tileset.json`.
    pub bytes: usize,
}

/// Writes `asset` as a 3D Tiles 1.1 tileset at `path` (`.../tileset.json`) with its tiles in a
/// new folder beside it, and deletes the tiles folder of the tileset `path` held before.
pub fn write_tileset(
    asset: &PointAsset<'_>,
    path: &Path,
    opts: &TileOptions,
) -> Result<Written, IoError> {
    gltf_out::check_asset(asset)?;
    if opts.tile_points == 0 {
        return Err(TilesError::TilePoints.into());
    }
    let frame = Frame::new(asset);
    let root = build_tree(&frame.points, opts);
    let previous = previous_folder(path);
    let folder = NewFolder::create(super::output_folder(path))?;
    let nodes = root.flatten();
    let tile_bytes = write_tiles(asset, &frame, &nodes, &folder.path)?;
    let doc = tileset_json(asset, &frame, &root, folder.name());
    let mut json = serde_json::to_vec_pretty(&doc).map_err(|e| TilesError::Json(e.to_string()))?;
    json.push(b'\n');
    super::write_atomic(path, &json)?;
    let folder = folder.keep();
    if let Some(old) = previous.filter(|old| *old != folder) {
        // The new tileset is in place: a folder that cannot be deleted is left, not a failure.
        if let Err(e) = fs::remove_dir_all(&old) {
            tracing::warn!(folder = %old.display(), error = %e, "cannot delete the old tiles");
        }
    }
    Ok(Written {
        folder,
        tiles: nodes.len(),
        bytes: tile_bytes + json.len(),
    })
}

// ---------------------------------------------------------------------------------------------
// Axes

/// Input axes to the tileset's Z-up frame: a Y-up input is turned as glTF content is
/// (y-up to z-up), a Z-up one stays.
fn to_tiles(v: DVec3, up: UpAxis) -> DVec3 {
    match up {
        UpAxis::Z => v,
        UpAxis::Y => DVec3::new(v.x, -v.z, v.y),
    }
}

/// The tileset's frame to glTF content: the inverse of the viewer's y-up-to-z-up turn.
fn tiles_to_gltf(v: Vec3) -> Vec3 {
    Vec3::new(v.x, v.z, -v.y)
}

/// Input axes to glTF content axes, for positions and directions (an exact permutation with
/// signs: no rounding).
fn to_gltf(v: Vec3, up: UpAxis) -> Vec3 {
    tiles_to_gltf(to_tiles(v.as_dvec3(), up).as_vec3())
}

/// The points in the tileset's frame, relative to the root's translation.
struct Frame {
    up: UpAxis,
    /// The asset's origin in the tileset's frame: the root's translation.
    origin: DVec3,
    points: Vec<Vec3>,
}

impl Frame {
    fn new(asset: &PointAsset<'_>) -> Frame {
        let up = asset.up;
        Frame {
            up,
            origin: to_tiles(asset.origin, up),
            points: asset
                .positions
                .iter()
                .map(|p| to_tiles(p.as_dvec3(), up).as_vec3())
                .collect(),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The octree

/// An axis-aligned box, in f64 (the f32 points are exact in it).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Bounds {
    lo: DVec3,
    hi: DVec3,
}

impl Bounds {
    fn of(points: &[Vec3], indices: &[u32]) -> Bounds {
        indices.iter().fold(
            Bounds {
                lo: DVec3::INFINITY,
                hi: DVec3::NEG_INFINITY,
            },
            |b, &i| {
                let p = points[i as usize].as_dvec3();
                Bounds {
                    lo: b.lo.min(p),
                    hi: b.hi.max(p),
                }
            },
        )
    }
}

/// A node's cube: the region its grid covers and its octants split.
#[derive(Debug, Clone, Copy)]
struct Cube {
    lo: DVec3,
    edge: f64,
}

impl Cube {
    /// The smallest cube at `b.lo` holding `b` (a cloud of one point gets edge 1).
    fn around(b: &Bounds) -> Cube {
        let edge = (b.hi - b.lo).max_element();
        Cube {
            lo: b.lo,
            edge: if edge > 0.0 { edge } else { 1.0 },
        }
    }

    /// The octant of `p`: bit 0 x, bit 1 y, bit 2 z, set in the upper half.
    fn octant(&self, p: DVec3) -> usize {
        let mid = self.lo + DVec3::splat(self.edge / 2.0);
        usize::from(p.x >= mid.x)
            | (usize::from(p.y >= mid.y) << 1)
            | (usize::from(p.z >= mid.z) << 2)
    }

    fn child(&self, octant: usize) -> Cube {
        let half = self.edge / 2.0;
        let bit = |b: usize| if octant & b != 0 { half } else { 0.0 };
        Cube {
            lo: self.lo + DVec3::new(bit(1), bit(2), bit(4)),
            edge: half,
        }
    }

    /// The index of `p`'s cell in the node's [`GRID`]^3 grid.
    fn cell(&self, p: DVec3) -> usize {
        let g = f64::from(GRID);
        let c = ((p - self.lo) / self.edge * g).floor();
        let axis = |v: f64| v.clamp(0.0, g - 1.0) as usize;
        let n = GRID as usize;
        axis(c.x) + n * (axis(c.y) + n * axis(c.z))
    }
}

/// One tile: the points it draws and where its subtree lies.
#[derive(Debug)]
struct Node {
    /// The octree path: `r` for the root, then one octant digit per level (`r07`); the tile's
    /// file stem.
    name: String,
    /// Indices of the points this tile draws, ascending.
    points: Vec<u32>,
    /// The points of the whole subtree (this tile and its descendants).
    bounds: Bounds,
    /// 0 for a leaf, else the edge of a grid cell: the spacing of the subsample.
    geometric_error: f64,
    children: Vec<Node>,
}

impl Node {
    /// Every node, parents before children.
    fn flatten(&self) -> Vec<&Node> {
        let mut out = vec![self];
        let mut i = 0;
        while i < out.len() {
            out.extend(out[i].children.iter());
            i += 1;
        }
        out
    }
}

/// The octree over all of `points`.
fn build_tree(points: &[Vec3], opts: &TileOptions) -> Node {
    let all: Vec<u32> = (0..points.len() as u32).collect();
    let bounds = Bounds::of(points, &all);
    build(points, all, bounds, Cube::around(&bounds), "r".into(), opts)
}

/// A node over `indices` (ascending, inside `cube`, with `bounds`): a leaf when they are few
/// enough or the tree deep enough, else a subsample and up to eight children built in
/// parallel.
fn build(
    points: &[Vec3],
    indices: Vec<u32>,
    bounds: Bounds,
    cube: Cube,
    name: String,
    opts: &TileOptions,
) -> Node {
    let leaf = |points: Vec<u32>, name: String| Node {
        name,
        points,
        bounds,
        geometric_error: 0.0,
        children: Vec::new(),
    };
    if indices.len() <= opts.tile_points || name.len() > MAX_DEPTH {
        return leaf(indices, name);
    }
    let (kept, rest) = subsample(points, &indices, &cube);
    if rest.is_empty() {
        return leaf(kept, name);
    }
    let children = split(points, rest, &cube)
        .into_par_iter()
        .map(|(octant, part)| {
            let b = Bounds::of(points, &part);
            let name = format!("{name}{octant}");
            build(points, part, b, cube.child(octant), name, opts)
        })
        .collect();
    Node {
        geometric_error: cube.edge / f64::from(GRID),
        name,
        points: kept,
        bounds,
        children,
    }
}

/// The first point of each occupied grid cell (kept by the node) and the others (passed on),
/// both in the order of `indices`. A bit per cell marks the cells seen.
fn subsample(points: &[Vec3], indices: &[u32], cube: &Cube) -> (Vec<u32>, Vec<u32>) {
    let cells = (GRID as usize).pow(3);
    let mut seen = vec![0u64; cells.div_ceil(64)];
    let mut kept = Vec::new();
    let mut rest = Vec::with_capacity(indices.len());
    for &i in indices {
        let c = cube.cell(points[i as usize].as_dvec3());
        let (word, bit) = (c / 64, 1u64 << (c % 64));
        if seen[word] & bit == 0 {
            seen[word] |= bit;
            kept.push(i);
        } else {
            rest.push(i);
        }
    }
    (kept, rest)
}

/// `indices` by octant of `cube`, each list in the order of `indices`; empty octants left out.
fn split(points: &[Vec3], indices: Vec<u32>, cube: &Cube) -> Vec<(usize, Vec<u32>)> {
    let mut parts: Vec<Vec<u32>> = vec![Vec::new(); 8];
    for i in indices {
        parts[cube.octant(points[i as usize].as_dvec3())].push(i);
    }
    parts
        .into_iter()
        .enumerate()
        .filter(|(_, p)| !p.is_empty())
        .collect()
}

// ---------------------------------------------------------------------------------------------
// tileset.json

/// The tileset: `asset` (version 1.1, the report in `extras.aobake`), the top-level error
/// (the root cube's edge: what is lost when nothing is drawn) and the root.
fn tileset_json(asset: &PointAsset<'_>, frame: &Frame, root: &Node, folder: &str) -> Value {
    let pad = Cube::around(&root.bounds).edge / Q;
    let mut root_json = tile_json(root, folder, pad);
    root_json["refine"] = json!("ADD");
    let o = frame.origin;
    if o != DVec3::ZERO {
        // Column-major 4x4: a translation by the origin.
        let m = [
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, o.x, o.y, o.z, 1.0,
        ];
        root_json["transform"] = json!(m);
    }
    json!({
        "asset": {
            "version": "1.1",
            "generator": GENERATOR,
            "extras": { "aobake": asset.extras.clone() },
        },
        "geometricError": Cube::around(&root.bounds).edge,
        "root": root_json,
    })
}

/// A tile and its children: box, error, content.
fn tile_json(node: &Node, folder: &str, pad: f64) -> Value {
    let b = &node.bounds;
    let c = (b.lo + b.hi) / 2.0;
    let h = (b.hi - b.lo) / 2.0 + DVec3::splat(pad);
    let mut tile = json!({
        "boundingVolume": {
            "box": [c.x, c.y, c.z, h.x, 0.0, 0.0, 0.0, h.y, 0.0, 0.0, 0.0, h.z],
        },
        "geometricError": node.geometric_error,
        "content": { "uri": format!("{folder}/{}.glb", node.name) },
    });
    if !node.children.is_empty() {
        let children: Vec<Value> = node
            .children
            .iter()
            .map(|c| tile_json(c, folder, pad))
            .collect();
        tile["children"] = Value::Array(children);
    }
    tile
}

// ---------------------------------------------------------------------------------------------
// Tiles

/// Encodes and writes every tile into `folder` (in parallel); returns their bytes.
fn write_tiles(
    asset: &PointAsset<'_>,
    frame: &Frame,
    nodes: &[&Node],
    folder: &Path,
) -> Result<usize, IoError> {
    let sizes: Vec<usize> = nodes
        .par_iter()
        .map(|node| {
            let glb = tile_glb(asset, frame.up, &node.points)?;
            let path = folder.join(format!("{}.glb", node.name));
            write_new(&path, &glb).map_err(|source| TilesError::Tile {
                path: path.display().to_string(),
                source,
            })?;
            Ok(glb.len())
        })
        .collect::<Result<_, IoError>>()?;
    sync_folder(folder).map_err(|source| TilesError::Folder {
        path: folder.display().to_string(),
        source,
    })?;
    Ok(sizes.iter().sum())
}

/// Creates `path` (which must not exist) and writes `bytes` to disk.
fn write_new(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = fs::File::create_new(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// Makes the folder's entries durable before `tileset.json` names them (a no-op off Unix).
fn sync_folder(folder: &Path) -> std::io::Result<()> {
    if cfg!(unix) {
        fs::File::open(folder)?.sync_all()?;
    }
    Ok(())
}

/// The quantization of one tile: glTF position = translation + scale * q / 65535.
struct Quantization {
    translation: DVec3,
    scale: f64,
}

impl Quantization {
    /// Over the tile's own points (glTF axes), with one scale for all axes: the largest
    /// extent (1 for a single point).
    fn over(points: &[Vec3]) -> Quantization {
        let (lo, hi) = points
            .iter()
            .fold((DVec3::INFINITY, DVec3::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.as_dvec3()), hi.max(p.as_dvec3()))
            });
        let extent = (hi - lo).max_element();
        Quantization {
            translation: lo,
            scale: if extent > 0.0 { extent } else { 1.0 },
        }
    }

    fn quantize(&self, p: Vec3) -> [u16; 3] {
        let q = ((p.as_dvec3() - self.translation) / self.scale * Q).round();
        let c = |v: f64| v.clamp(0.0, Q) as u16;
        [c(q.x), c(q.y), c(q.z)]
    }
}

/// One tile's GLB: the points `indices` of `asset`, turned to glTF axes.
fn tile_glb(asset: &PointAsset<'_>, up: UpAxis, indices: &[u32]) -> Result<Vec<u8>, IoError> {
    let at = |i: &u32| *i as usize;
    let positions: Vec<Vec3> = indices
        .iter()
        .map(|i| to_gltf(asset.positions[at(i)], up))
        .collect();
    let quant = Quantization::over(&positions);
    let q: Vec<[u16; 3]> = positions.iter().map(|&p| quant.quantize(p)).collect();
    let direction = |v: Vec3| to_gltf(super::unit_normal(v), up);
    let mut buf = Buffer::default();
    buf.positions(&q);
    buf.normals(indices.iter().map(|i| direction(asset.normals[at(i)])));
    buf.colors(indices.iter().map(|i| asset.colors[at(i)]));
    buf.floats(indices.iter().map(|i| [asset.ao[at(i)].clamp(0.0, 1.0)]));
    if let Some(bent) = asset.bent_normals {
        buf.floats(indices.iter().map(|i| direction(bent[at(i)]).to_array()));
    }
    let doc = tile_document(&buf, &q, &quant);
    gltf_out::glb_container(&doc, buf.bin)
}

/// The binary buffer of a tile and its views.
#[derive(Default)]
struct Buffer {
    bin: Vec<u8>,
    /// (offset, length, stride) of each view, in attribute order.
    views: Vec<(usize, usize, Option<usize>)>,
}

impl Buffer {
    /// Quantized positions: 6 bytes and 2 of padding per point, since every vertex attribute
    /// element starts on 4 bytes in glTF.
    fn positions(&mut self, q: &[[u16; 3]]) {
        let offset = self.bin.len();
        for p in q {
            for v in p.iter().chain(&[0]) {
                self.bin.extend_from_slice(&v.to_le_bytes());
            }
        }
        self.views.push((offset, self.bin.len() - offset, Some(8)));
    }

    /// Unit normals as normalized signed bytes (`KHR_mesh_quantization`): 3 bytes and 1 of
    /// padding per point, within half a step of 1/127 per component. A quarter of the f32
    /// bytes, and 38-41% less to send once gzip or brotli has had its share (docs/formats.md).
    fn normals(&mut self, values: impl Iterator<Item = Vec3>) {
        let offset = self.bin.len();
        for n in values {
            for v in n.to_array() {
                let q = (v.clamp(-1.0, 1.0) * I8_MAX).round() as i8;
                self.bin.push(q.to_le_bytes()[0]);
            }
            self.bin.push(0);
        }
        self.views.push((offset, self.bin.len() - offset, Some(4)));
    }

    /// Linear RGBA as normalized unsigned shorts (glTF core): never 8-bit, which would band
    /// dark tones (SPEC section 5).
    fn colors(&mut self, values: impl Iterator<Item = Vec4>) {
        let offset = self.bin.len();
        for c in values {
            for v in c.clamp(Vec4::ZERO, Vec4::ONE).to_array() {
                let q = (f64::from(v) * Q).round() as u16;
                self.bin.extend_from_slice(&q.to_le_bytes());
            }
        }
        self.views.push((offset, self.bin.len() - offset, None));
    }

    /// A tightly packed float attribute.
    fn floats<const N: usize>(&mut self, values: impl Iterator<Item = [f32; N]>) {
        let offset = self.bin.len();
        for v in values {
            gltf_out::put(&mut self.bin, &v);
        }
        self.views.push((offset, self.bin.len() - offset, None));
    }
}

/// The glTF JSON of a tile: one node (the dequantization), one mesh, one POINTS primitive.
fn tile_document(buf: &Buffer, q: &[[u16; 3]], quant: &Quantization) -> Value {
    let n = q.len();
    let (lo, hi) = q.iter().fold(([u16::MAX; 3], [0u16; 3]), |(lo, hi), p| {
        (
            [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
            [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
        )
    });
    let views: Vec<Value> = buf
        .views
        .iter()
        .map(|&(offset, length, stride)| {
            let mut v = json!({
                "buffer": 0, "byteOffset": offset, "byteLength": length, "target": ARRAY_BUFFER,
            });
            if let Some(s) = stride {
                v["byteStride"] = json!(s);
            }
            v
        })
        .collect();
    let float = |view: usize, ty: &str| json!({ "bufferView": view, "componentType": FLOAT, "count": n, "type": ty });
    let mut accessors = vec![
        // min/max of a normalized accessor are the integers stored (glTF 2.0, 3.6.2.5).
        json!({
            "bufferView": 0, "componentType": UNSIGNED_SHORT, "normalized": true,
            "count": n, "type": "VEC3", "min": lo, "max": hi,
        }),
        json!({
            "bufferView": 1, "componentType": BYTE, "normalized": true, "count": n, "type": "VEC3",
        }),
        json!({
            "bufferView": 2, "componentType": UNSIGNED_SHORT, "normalized": true, "count": n,
            "type": "VEC4",
        }),
        float(3, "SCALAR"),
    ];
    let mut attributes = json!({ "POSITION": 0, "NORMAL": 1, "COLOR_0": 2, "_AO": 3 });
    if buf.views.len() > 4 {
        accessors.push(float(4, "VEC3"));
        attributes["_BENT_NORMAL"] = json!(4);
    }
    let t = quant.translation;
    let s = quant.scale;
    json!({
        "asset": { "version": "2.0", "generator": GENERATOR },
        "extensionsUsed": [UNLIT, QUANTIZATION],
        "extensionsRequired": [QUANTIZATION],
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0, "translation": [t.x, t.y, t.z], "scale": [s, s, s] }],
        "meshes": [{
            "primitives": [{ "attributes": attributes, "material": 0, "mode": POINTS }],
        }],
        "materials": [gltf_out::unlit_material()],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{ "byteLength": buf.bin.len() }],
    })
}

// ---------------------------------------------------------------------------------------------
// Folders

/// A tiles folder being written: deleted when dropped unless kept.
struct NewFolder {
    path: PathBuf,
    name: String,
    keep: bool,
}

impl NewFolder {
    /// A new `tiles-XXXXXXXX` folder in `dir`, under a random name (created here, so no other
    /// run can take it; a name taken already is drawn again).
    fn create(dir: &Path) -> Result<NewFolder, IoError> {
        let mut tries = 0;
        loop {
            let id = uuid::Uuid::new_v4().simple().to_string();
            let name = format!("{FOLDER_PREFIX}{}", &id[..8]);
            let path = dir.join(&name);
            match fs::create_dir(&path) {
                Ok(()) => {
                    return Ok(NewFolder {
                        path,
                        name,
                        keep: false,
                    })
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && tries < 16 => tries += 1,
                Err(source) => {
                    let path = path.display().to_string();
                    return Err(TilesError::Folder { path, source }.into());
                }
            }
        }
    }

    fn name(&self) -> &str {
        &self.name
    }

    /// The folder stays; its path.
    fn keep(mut self) -> PathBuf {
        self.keep = true;
        std::mem::take(&mut self.path)
    }
}

impl Drop for NewFolder {
    fn drop(&mut self) {
        if !self.keep {
            let _ = fs::remove_dir_all(&self.path);
        }
    }
}

/// Whether `name` is one this writer gives a tiles folder.
fn is_folder_name(name: &str) -> bool {
    name.strip_prefix(FOLDER_PREFIX).is_some_and(|id| {
        id.len() == 8
            && id
                .bytes()
                .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
    })
}

/// The tiles folder the tileset now at `path` names, when it is one this writer made: the
/// first segment of the root's content URI, a `tiles-XXXXXXXX` folder (not a symlink) beside
/// `path`. Anything else (no file, another JSON, a URI leading elsewhere) is left alone.
fn previous_folder(path: &Path) -> Option<PathBuf> {
    use std::io::Read as _;
    let mut text = Vec::new();
    // Our tileset.json files are small; a huge file at that path is not one of them.
    fs::File::open(path)
        .ok()?
        .take(64 << 20)
        .read_to_end(&mut text)
        .ok()?;
    let doc: Value = serde_json::from_slice(&text).ok()?;
    let uri = doc["root"]["content"]["uri"].as_str()?;
    let (name, _) = uri.split_once('/')?;
    if !is_folder_name(name) {
        return None;
    }
    let folder = super::output_folder(path).join(name);
    let meta = fs::symlink_metadata(&folder).ok()?;
    meta.is_dir().then_some(folder)
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::io::test_asset::Data;

    /// `n` points on a wavy strip ten points wide, deterministic: long against its 1 cm
    /// spacing, so that a root cell holds many points and the tree goes deep.
    fn sheet(n: usize) -> Data {
        let positions: Vec<Vec3> = (0..n)
            .map(|i| {
                let (x, z) = ((i / 10) as f32 * 0.01, (i % 10) as f32 * 0.01);
                Vec3::new(x, (x * 7.0).sin() * 0.1, z)
            })
            .collect();
        Data {
            normals: vec![Vec3::Y; n],
            colors: (0..n).map(|i| Vec4::splat((i % 7) as f32 / 7.0)).collect(),
            ao: (0..n).map(|i| (i % 11) as f32 / 10.0).collect(),
            positions,
            extras: json!({"method": "horizon"}),
        }
    }

    fn asset(d: &Data, up: UpAxis) -> PointAsset<'_> {
        d.asset(DVec3::new(1000.0, 2000.0, 3000.0), up)
    }

    #[test]
    fn turning_into_gltf_undoes_the_viewers_turn() {
        let p = DVec3::new(1.0, 2.0, 3.0);
        // The viewer's y-up-to-z-up turn: (x, y, z) -> (x, -z, y).
        let viewer = |g: Vec3| DVec3::new(g.x.into(), (-g.z).into(), g.y.into());
        for up in [UpAxis::Y, UpAxis::Z] {
            let g = to_gltf(p.as_vec3(), up);
            assert_eq!(viewer(g), to_tiles(p, up), "{up:?}");
        }
        // A Z-up input comes out as it went in; a Y-up one stands with its +Y along +Z.
        assert_eq!(to_tiles(p, UpAxis::Z), p);
        assert_eq!(to_tiles(DVec3::Y, UpAxis::Y), DVec3::Z);
    }

    #[test]
    fn every_point_is_in_exactly_one_tile() {
        let d = sheet(20_000);
        let frame = Frame::new(&asset(&d, UpAxis::Y));
        let root = build_tree(&frame.points, &TileOptions { tile_points: 1000 });
        let nodes = root.flatten();
        assert!(nodes.iter().any(|n| n.name.len() >= 3), "at least 3 levels");
        let mut all: Vec<u32> = nodes.iter().flat_map(|n| n.points.clone()).collect();
        all.sort_unstable();
        assert_eq!(all, (0..20_000).collect::<Vec<u32>>());
        for n in &nodes {
            assert!(n.points.windows(2).all(|w| w[0] < w[1]), "input order");
            if n.children.is_empty() {
                assert!(n.points.len() <= 1000 && n.geometric_error == 0.0);
            }
            for c in &n.children {
                assert!(c.geometric_error < n.geometric_error);
                assert!(
                    c.bounds.lo.cmpge(n.bounds.lo).all() && c.bounds.hi.cmple(n.bounds.hi).all()
                );
            }
        }
    }

    #[test]
    fn coincident_points_stop_at_the_depth_limit() {
        let mut d = sheet(3000);
        d.positions.iter_mut().for_each(|p| *p = Vec3::ONE);
        let frame = Frame::new(&asset(&d, UpAxis::Y));
        let root = build_tree(&frame.points, &TileOptions { tile_points: 10 });
        let nodes = root.flatten();
        let deepest = nodes.iter().map(|n| n.name.len()).max().unwrap();
        assert_eq!(deepest, MAX_DEPTH + 1);
        assert_eq!(nodes.iter().map(|n| n.points.len()).sum::<usize>(), 3000);
    }

    #[test]
    fn quantization_is_within_half_a_step() {
        let pts = [
            Vec3::new(-1.0, 2.0, 0.5),
            Vec3::new(3.0, 2.0, 0.25),
            Vec3::new(0.1, 2.5, 0.3),
        ];
        let q = Quantization::over(&pts);
        assert_eq!(q.scale, 4.0);
        for p in pts {
            let [x, y, z] = q.quantize(p);
            let back = q.translation + DVec3::new(x.into(), y.into(), z.into()) * q.scale / Q;
            assert!((back - p.as_dvec3()).abs().max_element() <= q.scale / Q / 2.0 + 1e-9);
        }
    }

    #[test]
    fn only_our_folder_names_are_taken_for_old_tiles() {
        assert!(is_folder_name("tiles-0123abcd"));
        for bad in [
            "tiles-0123abc",
            "tiles-0123ABCD",
            "tiles-../../x",
            "tile-01234567",
            "..",
        ] {
            assert!(!is_folder_name(bad), "{bad}");
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tileset.json");
        let other = dir.path().join("elsewhere");
        fs::create_dir(&other).unwrap();
        for uri in [
            "../elsewhere/r.glb",
            "elsewhere/r.glb",
            "tiles-0000000g/r.glb",
            "r.glb",
        ] {
            fs::write(
                &path,
                json!({"root": {"content": {"uri": uri}}}).to_string(),
            )
            .unwrap();
            assert_eq!(previous_folder(&path), None, "{uri}");
        }
        fs::write(&path, b"not json").unwrap();
        assert_eq!(previous_folder(&path), None);
    }

    #[test]
    fn a_failed_write_leaves_the_old_tileset_and_no_new_folder() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tileset.json");
        let d = sheet(5000);
        let opts = TileOptions { tile_points: 1000 };
        let first = write_tileset(&asset(&d, UpAxis::Z), &path, &opts).unwrap();
        let before = fs::read(&path).unwrap();
        let mut bad = sheet(5000);
        bad.ao[4321] = f32::NAN;
        assert!(write_tileset(&asset(&bad, UpAxis::Z), &path, &opts).is_err());
        assert!(write_tileset(
            &asset(&d, UpAxis::Z),
            &path,
            &TileOptions { tile_points: 0 }
        )
        .is_err());
        assert_eq!(fs::read(&path).unwrap(), before);
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
        assert!(names.contains(&first.folder));
        // And a second good write replaces the folder.
        let second = write_tileset(&asset(&d, UpAxis::Z), &path, &opts).unwrap();
        assert!(!first.folder.exists() && second.folder.is_dir());
    }
}
