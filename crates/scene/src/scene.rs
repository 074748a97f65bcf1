//! The scene model: solid axis-aligned boxes (walls, floor and ceiling slabs,
//! furniture, posters) and infinite planes, each face with a material, plus
//! lights. A bounding-volume hierarchy over the boxes answers ray queries.
//!
//! World frame: metres, z up, floor at z = 0.

use glam::{DVec3, Vec3A};

use crate::texture::{TextureId, Textures};
use crate::SceneError;

/// Surface appearance: `texture * tint`, the texture repeating every `scale`
/// metres horizontally (and `scale * aspect` vertically).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// None: a flat colour (`tint`).
    pub texture: Option<TextureId>,
    /// Metres per texture tile (width of one copy of the image).
    pub scale: f64,
    /// Base colour multiplied with the texture, RGB in [0, 1].
    pub tint: [f32; 3],
}

impl Material {
    pub fn textured(texture: TextureId, scale: f64, tint: [f32; 3]) -> Material {
        Material { texture: Some(texture), scale, tint }
    }

    pub fn flat(tint: [f32; 3]) -> Material {
        Material { texture: None, scale: 1.0, tint }
    }
}

/// A solid axis-aligned box. Its texture coordinates start at the box's own
/// corner, so a poster whose `scale` equals its width shows one whole image,
/// upright and unmirrored when seen from outside.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneBox {
    pub min: DVec3,
    pub max: DVec3,
    /// Materials of the faces in order -x, +x, -y, +y, -z, +z.
    pub faces: [Material; 6],
}

impl SceneBox {
    pub fn new(min: DVec3, max: DVec3, material: Material) -> SceneBox {
        SceneBox { min: min.min(max), max: min.max(max), faces: [material; 6] }
    }

    pub fn contains(&self, p: DVec3) -> bool {
        p.cmpge(self.min).all() && p.cmple(self.max).all()
    }

    /// Euclidean distance from `p` to the box (0 inside).
    pub fn distance(&self, p: DVec3) -> f64 {
        let d = (self.min - p).max(p - self.max).max(DVec3::ZERO);
        d.length()
    }
}

/// An infinite plane `normal . x = offset`, lit on both sides. Texture `u`
/// runs along `u_axis` (projected into the plane) from the point
/// `normal * offset`, `v` along `normal x u`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: DVec3,
    pub offset: f64,
    pub u_axis: DVec3,
    pub material: Material,
}

impl Plane {
    /// Plane through `point` with `normal` (normalised here).
    pub fn through(point: DVec3, normal: DVec3, u_axis: DVec3, material: Material) -> Plane {
        let n = normal.normalize_or_zero();
        Plane { normal: n, offset: n.dot(point), u_axis, material }
    }
}

/// A light; shading is `ambient + sum of lights` (Lambertian, no shadows).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Light {
    /// Light arriving from `towards_light` (direction from surface to light).
    Directional { towards_light: DVec3, intensity: f32 },
    /// Point light with falloff `1 / (1 + d^2 / radius^2)`.
    Point { position: DVec3, intensity: f32, radius: f64 },
}

/// A ray-surface intersection.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Ray parameter: with a direction whose camera-frame z is 1, this is the
    /// z-depth.
    pub t: f64,
    pub point: DVec3,
    /// Unit normal facing the ray origin.
    pub normal: DVec3,
    /// Texture coordinates in metres along the face.
    pub uv_m: (f64, f64),
    pub material: Material,
    /// Identifies the face hit: box index * 6 + face, or
    /// `planes_base + plane index`.
    pub surface: u32,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    min: DVec3,
    max: DVec3,
    /// Leaf: first index into `order`; inner: index of the left child (the
    /// right child is `first + 1`).
    first: u32,
    /// Leaf: number of boxes (> 0); inner: 0.
    count: u32,
}

/// A hierarchy node in f32 for traversal (bounds padded outwards by 1e-4 m
/// so rounding never loses a hit).
#[derive(Debug, Clone, Copy)]
struct FastNode {
    min: Vec3A,
    max: Vec3A,
    first: u32,
    count: u32,
}

const LEAF_SIZE: usize = 4;

/// A scene ready for ray queries.
#[derive(Debug, Clone)]
pub struct Scene {
    boxes: Vec<SceneBox>,
    planes: Vec<Plane>,
    lights: Vec<Light>,
    ambient: f32,
    textures: Textures,
    nodes: Vec<Node>,
    order: Vec<u32>,
    fast: Vec<FastNode>,
    /// Box bounds in f32, in hierarchy (`order`) order.
    leaf: Vec<(Vec3A, Vec3A)>,
}

impl Scene {
    /// Validates the primitives and builds the hierarchy.
    pub fn new(
        boxes: Vec<SceneBox>,
        planes: Vec<Plane>,
        lights: Vec<Light>,
        ambient: f32,
        textures: Textures,
    ) -> Result<Scene, SceneError> {
        let check_mat = |m: &Material, what: &str| -> Result<(), SceneError> {
            if !(m.scale.is_finite() && m.scale > 0.0) || m.tint.iter().any(|c| !c.is_finite() || *c < 0.0) {
                return Err(SceneError::InvalidScene(format!("{what}: bad material {m:?}")));
            }
            Ok(())
        };
        for (i, b) in boxes.iter().enumerate() {
            if !(b.min.is_finite() && b.max.is_finite()) || b.min.cmpgt(b.max).any() {
                return Err(SceneError::InvalidScene(format!("box {i}: bad extent {:?}..{:?}", b.min, b.max)));
            }
            for m in &b.faces {
                check_mat(m, &format!("box {i}"))?;
            }
        }
        for (i, p) in planes.iter().enumerate() {
            if !p.offset.is_finite() || !p.normal.is_finite() || (p.normal.length() - 1.0).abs() > 1e-6 {
                return Err(SceneError::InvalidScene(format!("plane {i}: normal must be unit length")));
            }
            let u = p.u_axis - p.normal * p.normal.dot(p.u_axis);
            if !u.is_finite() || u.length() < 1e-9 {
                return Err(SceneError::InvalidScene(format!("plane {i}: u_axis parallel to normal")));
            }
            check_mat(&p.material, &format!("plane {i}"))?;
        }
        if boxes.len() + planes.len() >= (u32::MAX / 8) as usize {
            return Err(SceneError::InvalidScene("too many primitives".into()));
        }
        if !ambient.is_finite() || ambient < 0.0 {
            return Err(SceneError::InvalidScene("ambient must be >= 0".into()));
        }
        let mut scene = Scene {
            boxes,
            planes,
            lights,
            ambient,
            textures,
            nodes: Vec::new(),
            order: Vec::new(),
            fast: Vec::new(),
            leaf: Vec::new(),
        };
        scene.build_bvh();
        Ok(scene)
    }

    pub fn boxes(&self) -> &[SceneBox] {
        &self.boxes
    }

    pub fn planes(&self) -> &[Plane] {
        &self.planes
    }

    pub fn lights(&self) -> &[Light] {
        &self.lights
    }

    pub fn ambient(&self) -> f32 {
        self.ambient
    }

    pub fn textures(&self) -> &Textures {
        &self.textures
    }

    /// Distance from `p` to the nearest box (0 inside one). Planes are not
    /// obstacles. `f64::INFINITY` for a scene without boxes.
    pub fn clearance(&self, p: DVec3) -> f64 {
        self.boxes.iter().map(|b| b.distance(p)).fold(f64::INFINITY, f64::min)
    }

    /// True when `p` is at least `margin` from every box.
    pub fn is_free(&self, p: DVec3, margin: f64) -> bool {
        self.clearance(p) >= margin
    }

    fn build_bvh(&mut self) {
        self.order = (0..self.boxes.len() as u32).collect();
        self.nodes.clear();
        if self.boxes.is_empty() {
            return;
        }
        self.nodes.push(Node { min: DVec3::ZERO, max: DVec3::ZERO, first: 0, count: 0 });
        let n = self.order.len();
        self.build_node(0, 0, n);
        let pad = Vec3A::splat(1e-4);
        self.fast = self
            .nodes
            .iter()
            .map(|n| FastNode {
                min: n.min.as_vec3a() - pad,
                max: n.max.as_vec3a() + pad,
                first: n.first,
                count: n.count,
            })
            .collect();
        self.leaf = self
            .order
            .iter()
            .map(|&i| (self.boxes[i as usize].min.as_vec3a(), self.boxes[i as usize].max.as_vec3a()))
            .collect();
    }

    fn build_node(&mut self, node: usize, start: usize, end: usize) {
        let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        for &i in &self.order[start..end] {
            lo = lo.min(self.boxes[i as usize].min);
            hi = hi.max(self.boxes[i as usize].max);
        }
        self.nodes[node].min = lo;
        self.nodes[node].max = hi;
        if end - start <= LEAF_SIZE {
            self.nodes[node].first = start as u32;
            self.nodes[node].count = (end - start) as u32;
            return;
        }
        let mid = self.partition(start, end, lo, hi);
        let left = self.nodes.len();
        self.nodes.push(Node { min: DVec3::ZERO, max: DVec3::ZERO, first: 0, count: 0 });
        self.nodes.push(Node { min: DVec3::ZERO, max: DVec3::ZERO, first: 0, count: 0 });
        self.nodes[node].first = left as u32;
        self.nodes[node].count = 0;
        self.build_node(left, start, mid);
        self.build_node(left + 1, mid, end);
    }

    /// Reorders `order[start..end]` into two non-empty halves and returns
    /// the split point: the binned surface-area-heuristic split, or the
    /// median along the longest axis when SAH finds nothing better. Both use
    /// stable orderings, so the hierarchy is a pure function of the box list.
    fn partition(&mut self, start: usize, end: usize, lo: DVec3, hi: DVec3) -> usize {
        const BINS: usize = 16;
        let boxes = &self.boxes;
        let centre = |i: u32| (boxes[i as usize].min + boxes[i as usize].max) * 0.5;
        let (mut clo, mut chi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        for &i in &self.order[start..end] {
            clo = clo.min(centre(i));
            chi = chi.max(centre(i));
        }
        let n = end - start;
        let bin_of = |i: u32, axis: usize| -> usize {
            let ext = chi[axis] - clo[axis];
            (((centre(i)[axis] - clo[axis]) / ext * BINS as f64) as usize).min(BINS - 1)
        };
        let mut best: Option<(f64, usize, usize)> = None; // (cost, axis, split bin)
        for axis in 0..3 {
            if chi[axis] - clo[axis] <= 1e-12 {
                continue;
            }
            let mut count = [0usize; BINS];
            let mut bounds = [(DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)); BINS];
            for &i in &self.order[start..end] {
                let b = bin_of(i, axis);
                count[b] += 1;
                bounds[b].0 = bounds[b].0.min(boxes[i as usize].min);
                bounds[b].1 = bounds[b].1.max(boxes[i as usize].max);
            }
            // Right-to-left sweep of areas and counts.
            let mut right = [(0.0f64, 0usize); BINS];
            let (mut rlo, mut rhi, mut rn) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY), 0);
            for b in (1..BINS).rev() {
                rlo = rlo.min(bounds[b].0);
                rhi = rhi.max(bounds[b].1);
                rn += count[b];
                right[b] = (area(rlo, rhi), rn);
            }
            let (mut llo, mut lhi, mut ln) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY), 0);
            for b in 0..BINS - 1 {
                llo = llo.min(bounds[b].0);
                lhi = lhi.max(bounds[b].1);
                ln += count[b];
                let (ra, rn) = right[b + 1];
                if ln == 0 || rn == 0 {
                    continue;
                }
                let cost = ln as f64 * area(llo, lhi) + rn as f64 * ra;
                if best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, axis, b));
                }
            }
        }
        if let Some((_, axis, split)) = best {
            let mut left: Vec<u32> = Vec::with_capacity(n);
            let mut rightv: Vec<u32> = Vec::with_capacity(n);
            for &i in &self.order[start..end] {
                if bin_of(i, axis) <= split {
                    left.push(i);
                } else {
                    rightv.push(i);
                }
            }
            let mid = start + left.len();
            if mid > start && mid < end {
                self.order[start..mid].copy_from_slice(&left);
                self.order[mid..end].copy_from_slice(&rightv);
                return mid;
            }
        }
        let ext = hi - lo;
        let axis = if ext.x >= ext.y && ext.x >= ext.z {
            0
        } else if ext.y >= ext.z {
            1
        } else {
            2
        };
        self.order[start..end].sort_by(|&a, &b| centre(a)[axis].total_cmp(&centre(b)[axis]));
        start + n / 2
    }

    /// Nearest box entry along the ray, searched in f32 (SIMD-friendly;
    /// the caller recomputes the parameter in f64). Ties go to the lower box
    /// index, so the answer does not depend on the traversal order.
    fn traverse(&self, origin: DVec3, dir: DVec3, t_min: f64, t_max: f64) -> Option<(u32, usize)> {
        if self.fast.is_empty() {
            return None;
        }
        let o = origin.as_vec3a();
        let d = dir.as_vec3a();
        let inv = Vec3A::ONE / d;
        let t_min = t_min as f32;
        let mut best_t = t_max as f32;
        let mut best: Option<(u32, usize)> = None;
        let mut stack = [0u32; 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let node = &self.fast[stack[sp] as usize];
            if slab32(node.min, node.max, o, inv, t_min, best_t).is_none() {
                continue;
            }
            if node.count > 0 {
                for k in node.first..node.first + node.count {
                    let (mn, mx) = self.leaf[k as usize];
                    if let Some((t, face)) = box_entry32(mn, mx, o, d, inv) {
                        let bi = self.order[k as usize];
                        if t > t_min && (t < best_t || (t == best_t && best.is_some_and(|(j, _)| bi < j))) {
                            best_t = t;
                            best = Some((bi, face));
                        }
                    }
                }
            } else if sp + 2 <= stack.len() {
                // Visit the nearer child first.
                let (l, r) = (node.first, node.first + 1);
                let (nl, nr) = (&self.fast[l as usize], &self.fast[r as usize]);
                let tl = slab32(nl.min, nl.max, o, inv, t_min, best_t);
                let tr = slab32(nr.min, nr.max, o, inv, t_min, best_t);
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b { (l, r) } else { (r, l) };
                        stack[sp] = far;
                        stack[sp + 1] = near;
                        sp += 2;
                    }
                    (Some(_), None) => {
                        stack[sp] = l;
                        sp += 1;
                    }
                    (None, Some(_)) => {
                        stack[sp] = r;
                        sp += 1;
                    }
                    (None, None) => {}
                }
            }
        }
        best
    }

    /// Nearest intersection of `origin + t * dir` with `t_min < t < t_max`.
    /// Boxes are solid and seen from outside: a ray starting inside a box
    /// does not see that box.
    pub fn intersect(&self, origin: DVec3, dir: DVec3, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut best_t = t_max;
        let mut best: Option<(u32, usize)> = None; // (box, face)
        if let Some((bi, face)) = self.traverse(origin, dir, t_min, t_max) {
            // Exact f64 parameter of the entry face chosen by the f32 search.
            let b = &self.boxes[bi as usize];
            let axis = face / 2;
            let plane = if face % 2 == 0 { b.min[axis] } else { b.max[axis] };
            let t = (plane - origin[axis]) / dir[axis];
            if t.is_finite() && t > t_min && t < t_max {
                best_t = t;
                best = Some((bi, face));
            }
        }
        let mut plane_hit: Option<usize> = None;
        for (i, p) in self.planes.iter().enumerate() {
            let denom = p.normal.dot(dir);
            if denom.abs() < 1e-12 {
                continue;
            }
            let t = (p.offset - p.normal.dot(origin)) / denom;
            if t > t_min && t < best_t {
                best_t = t;
                plane_hit = Some(i);
                best = None;
            }
        }
        if let Some(i) = plane_hit {
            let p = &self.planes[i];
            let point = origin + dir * best_t;
            let normal = if p.normal.dot(dir) > 0.0 { -p.normal } else { p.normal };
            let u_dir = (p.u_axis - p.normal * p.normal.dot(p.u_axis)).normalize();
            let v_dir = p.normal.cross(u_dir);
            let rel = point - p.normal * p.offset;
            return Some(Hit {
                t: best_t,
                point,
                normal,
                uv_m: (rel.dot(u_dir), rel.dot(v_dir)),
                material: p.material,
                surface: (self.boxes.len() * 6 + i) as u32,
            });
        }
        let (bi, face) = best?;
        let b = &self.boxes[bi as usize];
        let point = origin + dir * best_t;
        let (normal, uv_m) = face_frame(b, face, point);
        Some(Hit { t: best_t, point, normal, uv_m, material: b.faces[face], surface: bi * 6 + face as u32 })
    }
}

/// Surface area of an AABB (up to the factor 2).
fn area(lo: DVec3, hi: DVec3) -> f64 {
    let d = (hi - lo).max(DVec3::ZERO);
    d.x * d.y + d.y * d.z + d.z * d.x
}

/// Entry parameter of the ray into an AABB clipped to (t_min, t_max), if any.
#[inline]
fn slab32(min: Vec3A, max: Vec3A, o: Vec3A, inv: Vec3A, t_min: f32, t_max: f32) -> Option<f32> {
    let t0 = (min - o) * inv;
    let t1 = (max - o) * inv;
    let enter = t0.min(t1).max_element().max(t_min);
    let exit = t0.max(t1).min_element().min(t_max);
    (enter <= exit).then_some(enter)
}

/// [`box_entry`] in f32.
#[inline]
fn box_entry32(min: Vec3A, max: Vec3A, o: Vec3A, dir: Vec3A, inv: Vec3A) -> Option<(f32, usize)> {
    let t0 = (min - o) * inv;
    let t1 = (max - o) * inv;
    let near = t0.min(t1);
    let exit = t0.max(t1).min_element();
    let (enter, axis) = if near.x >= near.y && near.x >= near.z {
        (near.x, 0)
    } else if near.y >= near.z {
        (near.y, 1)
    } else {
        (near.z, 2)
    };
    if enter.partial_cmp(&exit).is_none_or(|o| o == std::cmp::Ordering::Greater) || enter < 0.0 || !enter.is_finite() {
        return None;
    }
    Some((enter, axis * 2 + usize::from(dir[axis] < 0.0)))
}

/// Entry parameter and entry face of a ray into a solid box (f64 reference) (None when the
/// ray misses it or starts inside it).
#[cfg(test)]
fn box_entry(min: DVec3, max: DVec3, o: DVec3, dir: DVec3, inv: DVec3) -> Option<(f64, usize)> {
    let t0 = (min - o) * inv;
    let t1 = (max - o) * inv;
    let near = t0.min(t1);
    let far = t0.max(t1);
    let exit = far.x.min(far.y).min(far.z);
    let (enter, axis) = if near.x >= near.y && near.x >= near.z {
        (near.x, 0)
    } else if near.y >= near.z {
        (near.y, 1)
    } else {
        (near.z, 2)
    };
    if enter.partial_cmp(&exit).is_none_or(|o| o == std::cmp::Ordering::Greater) || enter < 0.0 || !enter.is_finite() {
        return None;
    }
    // Entering through the -axis face when travelling towards +axis.
    let face = axis * 2 + usize::from(dir[axis] < 0.0);
    Some((enter, face))
}

/// Outward normal and texture coordinates (metres) of a point on a box face.
/// Vertical faces: `u` runs to the viewer's right, `v` downwards from the
/// top edge. Horizontal faces: `u` along +x, `v` along -y (top) or +y
/// (bottom), both from the box corner.
#[inline]
fn face_frame(b: &SceneBox, face: usize, p: DVec3) -> (DVec3, (f64, f64)) {
    let (mn, mx) = (b.min, b.max);
    match face {
        0 => (DVec3::NEG_X, (mx.y - p.y, mx.z - p.z)),
        1 => (DVec3::X, (p.y - mn.y, mx.z - p.z)),
        2 => (DVec3::NEG_Y, (p.x - mn.x, mx.z - p.z)),
        3 => (DVec3::Y, (mx.x - p.x, mx.z - p.z)),
        4 => (DVec3::NEG_Z, (p.x - mn.x, p.y - mn.y)),
        _ => (DVec3::Z, (p.x - mn.x, mx.y - p.y)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(scene: &Scene, o: DVec3, d: DVec3) -> Option<(f64, u32)> {
        let inv = DVec3::ONE / d;
        let mut best: Option<(f64, u32)> = None;
        for (i, b) in scene.boxes.iter().enumerate() {
            if let Some((t, f)) = box_entry(b.min, b.max, o, d, inv) {
                if t > 1e-9 && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, (i * 6 + f) as u32));
                }
            }
        }
        best
    }

    #[test]
    fn bvh_matches_brute_force() {
        let scene = crate::builders::building(3, Textures::embedded().unwrap()).unwrap();
        let mut s = newton_rng::Stream::new(1, newton_rng::Purpose::Layout, 99);
        for _ in 0..2000 {
            let o = DVec3::new(s.uniform(0.3, 1.7), s.uniform(0.3, 15.7), s.uniform(0.2, 2.4));
            let d = DVec3::new(s.uniform(-1.0, 1.0), s.uniform(-1.0, 1.0), s.uniform(-1.0, 1.0));
            let a = scene.intersect(o, d, 1e-9, 1e3).map(|h| (h.t, h.surface));
            let b = brute(&scene, o, d);
            match (a, b) {
                (Some(a), Some(b)) => assert!((a.0 - b.0).abs() < 1e-9, "{a:?} {b:?}"),
                (a, b) => assert_eq!(a.is_some(), b.is_some()),
            }
        }
    }

    #[test]
    fn entry_face_and_normal() {
        let m = Material::flat([1.0; 3]);
        let scene = Scene::new(
            vec![SceneBox::new(DVec3::new(1.0, -1.0, -1.0), DVec3::new(2.0, 1.0, 1.0), m)],
            vec![],
            vec![],
            1.0,
            Textures::embedded().unwrap(),
        )
        .unwrap();
        let h = scene.intersect(DVec3::ZERO, DVec3::X, 1e-9, 10.0).unwrap();
        assert_eq!(h.surface, 0);
        assert!((h.t - 1.0).abs() < 1e-12 && h.normal == DVec3::NEG_X);
        let h = scene.intersect(DVec3::new(3.0, 0.0, 0.0), DVec3::NEG_X, 1e-9, 10.0).unwrap();
        assert_eq!(h.surface, 1);
        assert!(scene.intersect(DVec3::new(1.5, 0.0, 0.0), DVec3::X, 1e-9, 10.0).is_none());
        assert!((scene.clearance(DVec3::ZERO) - 1.0).abs() < 1e-12);
    }
}
