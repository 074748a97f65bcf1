//! Procedural scene builders, deterministic from a seed: every random choice
//! comes from a [`Stream`] keyed by (seed, layout, part index) and is drawn
//! in a fixed program order.
//!
//! - [`room`]: one room, x in [-3, 3], y in [-2.5, 2.5], z in [0, 2.7] (6 m x
//!   5 m x 2.7 m), brick walls, gravel floor, a door in the north wall with a
//!   small closet behind it, furniture along the walls with small objects on
//!   top, posters, and a low table in the middle.
//! - [`building`]: a rectangular corridor loop, outer walls x in [0, 24],
//!   y in [0, 16], corridor 2 m wide and 2.6 m high, around a block split
//!   into four rooms, each with a door onto the corridor and furniture;
//!   cabinets and posters along the corridor walls (none within 0.3 m of a
//!   corridor corner or a door).
//!
//! Obstacles along walls are at most 0.45 m (corridor) or 0.8 m (room) deep,
//! leaving the camera paths of `trajectory.rs` at least 0.5 m of
//! clearance.

use glam::DVec3;

use crate::scene::{Light, Material, Scene, SceneBox};
use crate::texture::{TextureId, Textures};
use crate::SceneError;
use newton_rng::{Purpose, Stream};

/// Wall thickness (m).
pub const WALL: f64 = 0.15;
/// Door opening width and height (m).
pub const DOOR_WIDTH: f64 = 0.9;
pub const DOOR_HEIGHT: f64 = 2.05;

/// Room interior half extents (x, y) and height (m).
pub const ROOM_HALF: (f64, f64) = (3.0, 2.5);
pub const ROOM_HEIGHT: f64 = 2.7;

/// Building outer interior size (x, y), corridor width and height (m).
pub const BUILDING_SIZE: (f64, f64) = (24.0, 16.0);
pub const CORRIDOR_WIDTH: f64 = 2.0;
pub const BUILDING_HEIGHT: f64 = 2.6;

/// Part indices of the layout streams.
mod part {
    pub const WALLS: u64 = 0;
    pub const FURNITURE: u64 = 1;
    pub const POSTERS: u64 = 2;
    pub const MISC: u64 = 3;
    pub const ROOMS: u64 = 10;
}

fn span(along_x: bool, a0: f64, a1: f64, c0: f64, c1: f64, z0: f64, z1: f64) -> (DVec3, DVec3) {
    if along_x {
        (DVec3::new(a0, c0, z0), DVec3::new(a1, c1, z1))
    } else {
        (DVec3::new(c0, a0, z0), DVec3::new(c1, a1, z1))
    }
}

/// A wall running along x (or y) from `a` to `b`, occupying `c0..c1` across,
/// from the floor to `height`, with door openings `doors` (sorted ranges
/// along the wall) of height [`DOOR_HEIGHT`].
#[allow(clippy::too_many_arguments)]
fn wall(
    out: &mut Vec<SceneBox>,
    along_x: bool,
    a: f64,
    b: f64,
    c0: f64,
    c1: f64,
    height: f64,
    doors: &[(f64, f64)],
    mat: Material,
) {
    let mut pos = a;
    for &(d0, d1) in doors {
        if d0 > pos {
            let (mn, mx) = span(along_x, pos, d0, c0, c1, 0.0, height);
            out.push(SceneBox::new(mn, mx, mat));
        }
        let (mn, mx) = span(along_x, d0, d1, c0, c1, DOOR_HEIGHT, height);
        out.push(SceneBox::new(mn, mx, mat));
        pos = d1;
    }
    if b > pos {
        let (mn, mx) = span(along_x, pos, b, c0, c1, 0.0, height);
        out.push(SceneBox::new(mn, mx, mat));
    }
}

/// One side of a free region along which objects are placed: the wall face
/// is at `face` (the coordinate across the wall), the free side is towards
/// `inward` (+1 or -1), objects go in `range` along the wall.
#[derive(Debug, Clone, Copy)]
struct Side {
    along_x: bool,
    range: (f64, f64),
    face: f64,
    inward: f64,
}

/// Size ranges (m) of the objects placed along a side.
#[derive(Debug, Clone, Copy)]
struct Furnish {
    depth: (f64, f64),
    width: (f64, f64),
    height: (f64, f64),
    gap: (f64, f64),
    /// Probability of a small object on top.
    clutter: f64,
}

const FURNITURE_TEXTURES: [TextureId; 7] = [
    TextureId::Coffee,
    TextureId::Chelsea,
    TextureId::Brick,
    TextureId::Gravel,
    TextureId::Grass,
    TextureId::Astronaut,
    TextureId::Rocket,
];

const POSTER_TEXTURES: [TextureId; 4] =
    [TextureId::Astronaut, TextureId::Rocket, TextureId::Chelsea, TextureId::Coffee];

fn random_tint(rng: &mut Stream, lo: f64) -> [f32; 3] {
    [rng.uniform(lo, 1.0) as f32, rng.uniform(lo, 1.0) as f32, rng.uniform(lo, 1.0) as f32]
}

fn random_material(rng: &mut Stream) -> Material {
    let tex = FURNITURE_TEXTURES[rng.index(FURNITURE_TEXTURES.len())];
    let scale = rng.uniform(0.4, 1.0);
    Material::textured(tex, scale, random_tint(rng, 0.55))
}

fn overlaps(a: (f64, f64), exclusions: &[(f64, f64)]) -> Option<f64> {
    exclusions.iter().filter(|e| a.0 < e.1 && e.0 < a.1).map(|e| e.1).reduce(f64::max)
}

/// Places furniture boxes (and small objects on top) along a side.
fn furnish(out: &mut Vec<SceneBox>, rng: &mut Stream, side: Side, spec: Furnish, exclusions: &[(f64, f64)]) {
    let mut pos = side.range.0 + rng.uniform(0.0, spec.gap.1);
    loop {
        let width = rng.uniform(spec.width.0, spec.width.1);
        let depth = rng.uniform(spec.depth.0, spec.depth.1);
        let height = rng.uniform(spec.height.0, spec.height.1);
        let mat = random_material(rng);
        let top = rng.chance(spec.clutter);
        let small = (rng.uniform(0.12, 0.35), rng.uniform(0.1, 0.3), rng.uniform(0.08, 0.35));
        let small_pos = (rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0));
        let small_mat = random_material(rng);
        let gap = rng.uniform(spec.gap.0, spec.gap.1);
        if pos + width > side.range.1 {
            break;
        }
        if let Some(end) = overlaps((pos, pos + width), exclusions) {
            pos = end + 0.05;
            continue;
        }
        let (c0, c1) = sorted(side.face, side.face + side.inward * depth);
        let (mn, mx) = span(side.along_x, pos, pos + width, c0, c1, 0.0, height);
        out.push(SceneBox::new(mn, mx, mat));
        if top {
            // A small object standing on the top face, inside its outline.
            let (sw, sd) = (small.0.min(width * 0.8), small.1.min(depth * 0.8));
            let a0 = pos + (width - sw) * small_pos.0;
            let off = (depth - sd) * small_pos.1;
            let (s0, s1) = sorted(side.face + side.inward * off, side.face + side.inward * (off + sd));
            let (mn, mx) = span(side.along_x, a0, a0 + sw, s0, s1, height, height + small.2);
            out.push(SceneBox::new(mn, mx, small_mat));
        }
        pos += width + gap;
    }
}

/// Hangs posters (2 cm thick boxes showing one whole photograph) along a side
/// with their bottom edge between `z_range.0` and the top at most `z_range.1`.
fn posters(
    out: &mut Vec<SceneBox>,
    rng: &mut Stream,
    textures: &Textures,
    side: Side,
    gap: (f64, f64),
    z_range: (f64, f64),
    exclusions: &[(f64, f64)],
) {
    let mut pos = side.range.0 + rng.uniform(0.2, gap.1);
    loop {
        let tex = POSTER_TEXTURES[rng.index(POSTER_TEXTURES.len())];
        let width = rng.uniform(0.45, 0.9);
        let height = width * textures.get(tex).aspect();
        let z0 = rng.uniform(z_range.0, (z_range.1 - height).max(z_range.0));
        let tint = random_tint(rng, 0.8);
        let g = rng.uniform(gap.0, gap.1);
        if pos + width > side.range.1 {
            break;
        }
        if let Some(end) = overlaps((pos, pos + width), exclusions) {
            pos = end + 0.05;
            continue;
        }
        let (c0, c1) = sorted(side.face, side.face + side.inward * 0.02);
        let (mn, mx) = span(side.along_x, pos, pos + width, c0, c1, z0, z0 + height);
        let mut b = SceneBox::new(mn, mx, Material::textured(tex, width, tint));
        // The edges of the board are flat.
        for (i, f) in b.faces.iter_mut().enumerate() {
            let facing = if side.along_x { 2 + usize::from(side.inward > 0.0) } else { usize::from(side.inward > 0.0) };
            if i != facing {
                *f = Material::flat([0.9, 0.9, 0.88]);
            }
        }
        out.push(b);
        pos += width + g;
    }
}

fn sorted(a: f64, b: f64) -> (f64, f64) {
    if a <= b {
        (a, b)
    } else {
        (b, a)
    }
}

fn wall_material(rng: &mut Stream) -> Material {
    let warm = rng.uniform(0.0, 1.0) as f32;
    let base = [0.75 + 0.2 * warm, 0.7 + 0.1 * warm, 0.65 + 0.25 * (1.0 - warm)];
    Material::textured(TextureId::Brick, rng.uniform(0.9, 1.4), base)
}

fn floor_material() -> Material {
    Material::textured(TextureId::Gravel, 1.0, [0.8, 0.68, 0.55])
}

fn ceiling_material() -> Material {
    Material::textured(TextureId::Grass, 2.0, [0.95, 0.95, 0.9])
}

/// Furnishes the four inner sides of a rectangular room `x0..x1` x `y0..y1`,
/// skipping `door` (a range along the side `door_side`: 0 south, 1 north,
/// 2 west, 3 east).
#[allow(clippy::too_many_arguments)]
fn furnish_room(
    out: &mut Vec<SceneBox>,
    rng: &mut Stream,
    textures: &Textures,
    (x0, x1, y0, y1): (f64, f64, f64, f64),
    door_side: usize,
    door: (f64, f64),
    spec: Furnish,
    height: f64,
) {
    let corner = spec.depth.1 + 0.05;
    let sides = [
        Side { along_x: true, range: (x0, x1), face: y0, inward: 1.0 },
        Side { along_x: true, range: (x0, x1), face: y1, inward: -1.0 },
        Side { along_x: false, range: (y0 + corner, y1 - corner), face: x0, inward: 1.0 },
        Side { along_x: false, range: (y0 + corner, y1 - corner), face: x1, inward: -1.0 },
    ];
    for (i, side) in sides.iter().enumerate() {
        // Keep the floor in front of a door clear.
        let excl: Vec<(f64, f64)> = if i == door_side { vec![(door.0 - 0.4, door.1 + 0.4)] } else { vec![] };
        furnish(out, rng, *side, spec, &excl);
        let pexcl: Vec<(f64, f64)> = if i == door_side { vec![(door.0 - 0.1, door.1 + 0.1)] } else { vec![] };
        let full = Side { range: if side.along_x { (x0, x1) } else { (y0, y1) }, ..*side };
        posters(out, rng, textures, full, (0.8, 2.5), (1.2, height - 0.25), &pexcl);
    }
}

/// The single-room scene (see the module docs).
pub fn room(seed: u64, textures: Textures) -> Result<Scene, SceneError> {
    let (hx, hy) = ROOM_HALF;
    let h = ROOM_HEIGHT;
    let mut boxes = Vec::new();
    let mut rng = Stream::new(seed, Purpose::Layout, part::WALLS);
    let door_x = rng.uniform(-hx + 1.2, hx - 1.2);
    let door = (door_x - DOOR_WIDTH / 2.0, door_x + DOOR_WIDTH / 2.0);
    let closet = (door_x - 0.9, door_x + 0.9, hy + WALL, hy + 1.5);
    let walls: Vec<Material> = (0..5).map(|_| wall_material(&mut rng)).collect();
    let get = |i: usize| walls.get(i).copied().unwrap_or_else(floor_material);

    // Floor and ceiling slabs cover the room and the closet.
    let (ymax, xmin, xmax) = (closet.3 + WALL, -hx - WALL, hx + WALL);
    boxes.push(SceneBox::new(DVec3::new(xmin, -hy - WALL, -0.1), DVec3::new(xmax, ymax, 0.0), floor_material()));
    boxes.push(SceneBox::new(DVec3::new(xmin, -hy - WALL, h), DVec3::new(xmax, ymax, h + 0.1), ceiling_material()));
    wall(&mut boxes, true, xmin, xmax, -hy - WALL, -hy, h, &[], get(0));
    wall(&mut boxes, true, xmin, xmax, hy, hy + WALL, h, &[door], get(1));
    wall(&mut boxes, false, -hy, hy, xmin, -hx, h, &[], get(2));
    wall(&mut boxes, false, -hy, hy, hx, xmax, h, &[], get(3));
    // Closet behind the door.
    let cm = get(4);
    wall(&mut boxes, true, closet.0 - WALL, closet.1 + WALL, closet.3, closet.3 + WALL, h, &[], cm);
    wall(&mut boxes, false, closet.2, closet.3, closet.0 - WALL, closet.0, h, &[], cm);
    wall(&mut boxes, false, closet.2, closet.3, closet.1, closet.1 + WALL, h, &[], cm);

    let mut frng = Stream::new(seed, Purpose::Layout, part::FURNITURE);
    let spec = Furnish { depth: (0.3, 0.8), width: (0.5, 1.4), height: (0.4, 2.0), gap: (0.2, 1.2), clutter: 0.6 };
    furnish_room(&mut boxes, &mut frng, &textures, (-hx, hx, -hy, hy), 1, door, spec, h);
    // A shelf in the closet, seen through the door.
    let shelf = random_material(&mut frng);
    boxes.push(SceneBox::new(
        DVec3::new(closet.0 + 0.1, closet.3 - 0.4, 0.0),
        DVec3::new(closet.1 - 0.1, closet.3, frng.uniform(1.2, 2.0)),
        shelf,
    ));

    let mut mrng = Stream::new(seed, Purpose::Layout, part::MISC);
    let (cx, cy) = (mrng.uniform(-0.2, 0.2), mrng.uniform(-0.15, 0.15));
    let (sx, sy, sz) = (mrng.uniform(0.4, 0.5), mrng.uniform(0.22, 0.3), mrng.uniform(0.4, 0.5));
    let table = random_material(&mut mrng);
    boxes.push(SceneBox::new(DVec3::new(cx - sx, cy - sy, 0.0), DVec3::new(cx + sx, cy + sy, sz), table));
    let cup = random_material(&mut mrng);
    let (ux, uy) = (cx + mrng.uniform(-0.25, 0.15), cy + mrng.uniform(-0.1, 0.0));
    boxes.push(SceneBox::new(DVec3::new(ux, uy, sz), DVec3::new(ux + 0.12, uy + 0.1, sz + 0.14), cup));

    let lights = vec![
        Light::Point { position: DVec3::new(-1.5, 0.0, h - 0.2), intensity: 0.7, radius: 2.5 },
        Light::Point { position: DVec3::new(1.5, 0.0, h - 0.2), intensity: 0.7, radius: 2.5 },
        Light::Directional { towards_light: DVec3::new(0.4, 0.3, 1.0).normalize(), intensity: 0.3 },
    ];
    Scene::new(boxes, vec![], lights, 0.6, textures)
}

/// The building scene (see the module docs).
pub fn building(seed: u64, textures: Textures) -> Result<Scene, SceneError> {
    let (w, d) = BUILDING_SIZE;
    let (c, h, t) = (CORRIDOR_WIDTH, BUILDING_HEIGHT, WALL);
    let mut boxes = Vec::new();
    let mut rng = Stream::new(seed, Purpose::Layout, part::WALLS);
    let outer = wall_material(&mut rng);
    let inner = wall_material(&mut rng);
    let split = (w / 2.0, d / 2.0);
    // Rooms: (x0, x1, y0, y1) interiors; south rooms open onto the south
    // corridor, north rooms onto the north corridor.
    let rooms = [
        (c + t, split.0 - t / 2.0, c + t, split.1 - t / 2.0),
        (split.0 + t / 2.0, w - c - t, c + t, split.1 - t / 2.0),
        (c + t, split.0 - t / 2.0, split.1 + t / 2.0, d - c - t),
        (split.0 + t / 2.0, w - c - t, split.1 + t / 2.0, d - c - t),
    ];
    let doors: Vec<(f64, f64)> = rooms
        .iter()
        .map(|r| {
            let x = rng.uniform(r.0 + 1.0, r.1 - 1.0);
            (x - DOOR_WIDTH / 2.0, x + DOOR_WIDTH / 2.0)
        })
        .collect();
    let (south_doors, north_doors) = (vec![doors[0], doors[1]], vec![doors[2], doors[3]]);

    boxes.push(SceneBox::new(DVec3::new(-t, -t, -0.1), DVec3::new(w + t, d + t, 0.0), floor_material()));
    boxes.push(SceneBox::new(DVec3::new(-t, -t, h), DVec3::new(w + t, d + t, h + 0.1), ceiling_material()));
    // Outer walls (interior faces at x = 0, w and y = 0, d).
    wall(&mut boxes, true, -t, w + t, -t, 0.0, h, &[], outer);
    wall(&mut boxes, true, -t, w + t, d, d + t, h, &[], outer);
    wall(&mut boxes, false, 0.0, d, -t, 0.0, h, &[], outer);
    wall(&mut boxes, false, 0.0, d, w, w + t, h, &[], outer);
    // Inner ring (corridor-side faces at x = c, w - c and y = c, d - c).
    wall(&mut boxes, true, c, w - c, c, c + t, h, &south_doors, inner);
    wall(&mut boxes, true, c, w - c, d - c - t, d - c, h, &north_doors, inner);
    wall(&mut boxes, false, c + t, d - c - t, c, c + t, h, &[], inner);
    wall(&mut boxes, false, c + t, d - c - t, w - c - t, w - c, h, &[], inner);
    // Partitions between the rooms.
    let part_mat = wall_material(&mut rng);
    wall(&mut boxes, false, c + t, d - c - t, split.0 - t / 2.0, split.0 + t / 2.0, h, &[], part_mat);
    wall(&mut boxes, true, c + t, split.0 - t / 2.0, split.1 - t / 2.0, split.1 + t / 2.0, h, &[], part_mat);
    wall(&mut boxes, true, split.0 + t / 2.0, w - c - t, split.1 - t / 2.0, split.1 + t / 2.0, h, &[], part_mat);

    // Corridor furniture and posters, away from corners and doors.
    let mut frng = Stream::new(seed, Purpose::Layout, part::FURNITURE);
    let mut prng = Stream::new(seed, Purpose::Layout, part::POSTERS);
    let spec = Furnish { depth: (0.2, 0.45), width: (0.4, 1.2), height: (0.3, 2.0), gap: (0.8, 3.0), clutter: 0.4 };
    let m = 0.3;
    let door_excl = |ds: &[(f64, f64)], pad: f64| ds.iter().map(|&(a, b)| (a - pad, b + pad)).collect::<Vec<_>>();
    let sides = [
        (Side { along_x: true, range: (c + m, w - c - m), face: 0.0, inward: 1.0 }, vec![]),
        (Side { along_x: true, range: (c + m, w - c - m), face: d, inward: -1.0 }, vec![]),
        (Side { along_x: false, range: (c + m, d - c - m), face: 0.0, inward: 1.0 }, vec![]),
        (Side { along_x: false, range: (c + m, d - c - m), face: w, inward: -1.0 }, vec![]),
        (Side { along_x: true, range: (c + m, w - c - m), face: c, inward: -1.0 }, door_excl(&south_doors, 0.3)),
        (Side { along_x: true, range: (c + m, w - c - m), face: d - c, inward: 1.0 }, door_excl(&north_doors, 0.3)),
        (Side { along_x: false, range: (c + m, d - c - m), face: c, inward: -1.0 }, vec![]),
        (Side { along_x: false, range: (c + m, d - c - m), face: w - c, inward: 1.0 }, vec![]),
    ];
    for (side, excl) in &sides {
        furnish(&mut boxes, &mut frng, *side, spec, excl);
        let pexcl = excl.iter().map(|&(a, b)| (a + 0.2, b - 0.2)).collect::<Vec<_>>();
        posters(&mut boxes, &mut prng, &textures, *side, (1.5, 4.0), (1.2, h - 0.25), &pexcl);
    }

    // Room furniture.
    let room_spec = Furnish { depth: (0.3, 0.9), width: (0.5, 1.6), height: (0.4, 2.0), gap: (0.3, 1.5), clutter: 0.5 };
    for (i, r) in rooms.iter().enumerate() {
        let mut rrng = Stream::new(seed, Purpose::Layout, part::ROOMS + i as u64);
        let door_side = if i < 2 { 0 } else { 1 };
        furnish_room(&mut boxes, &mut rrng, &textures, *r, door_side, doors[i], room_spec, h);
        // A table in the middle of the room.
        let (mx, my) = ((r.0 + r.1) / 2.0 + rrng.uniform(-1.0, 1.0), (r.2 + r.3) / 2.0 + rrng.uniform(-0.5, 0.5));
        let (sx, sy, sz) = (rrng.uniform(0.4, 0.9), rrng.uniform(0.3, 0.6), rrng.uniform(0.45, 0.8));
        let mat = random_material(&mut rrng);
        boxes.push(SceneBox::new(DVec3::new(mx - sx, my - sy, 0.0), DVec3::new(mx + sx, my + sy, sz), mat));
    }

    let mut lights = Vec::new();
    for x in [3.0, 9.0, 15.0, 21.0] {
        for y in [c / 2.0, d - c / 2.0] {
            lights.push(Light::Point { position: DVec3::new(x, y, h - 0.15), intensity: 0.7, radius: 3.0 });
        }
    }
    for y in [5.0, 11.0] {
        for x in [c / 2.0, w - c / 2.0] {
            lights.push(Light::Point { position: DVec3::new(x, y, h - 0.15), intensity: 0.7, radius: 3.0 });
        }
    }
    for r in &rooms {
        let p = DVec3::new((r.0 + r.1) / 2.0, (r.2 + r.3) / 2.0, h - 0.2);
        lights.push(Light::Point { position: p, intensity: 0.7, radius: 3.0 });
    }
    lights.push(Light::Directional { towards_light: DVec3::new(0.4, 0.3, 1.0).normalize(), intensity: 0.2 });
    Scene::new(boxes, vec![], lights, 0.6, textures)
}
