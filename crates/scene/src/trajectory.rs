//! Smooth hand-held-like camera paths as functions of time.
//!
//! Every trajectory is periodic with period [`Trajectory::duration`]: the
//! wobble is a sum of sines whose frequencies are whole multiples of
//! `1 / duration`, with phases drawn from the seed, so `pose_at(duration)`
//! equals `pose_at(0)` and the sequence closes a loop. Orientation is built
//! from yaw (about world +z, 0 = looking along +x), pitch (positive = up)
//! and roll (about the optical axis), with the OpenCV camera axes (x right,
//! y down, z forward).

use std::f64::consts::{PI, TAU};

use glam::{DMat3, DQuat, DVec3};
use newton_geom::Pose;

use crate::builders::{BUILDING_SIZE, CORRIDOR_WIDTH};
use newton_rng::{unit, Purpose, Stream};

/// World-from-camera rotation for a camera at `yaw`, `pitch`, `roll`
/// (radians) in a z-up world.
pub fn camera_rotation(yaw: f64, pitch: f64, roll: f64) -> DQuat {
    // yaw = pitch = roll = 0: camera z (forward) = world +x, camera x
    // (right) = world -y, camera y (down) = world -z.
    let base = DQuat::from_mat3(&DMat3::from_cols(DVec3::NEG_Y, DVec3::NEG_Z, DVec3::X));
    (DQuat::from_rotation_z(yaw) * base * DQuat::from_rotation_x(pitch) * DQuat::from_rotation_z(roll)).normalize()
}

/// A sum of sines with frequencies `k / period` (k whole), so it repeats
/// with the trajectory.
#[derive(Debug, Clone, Default)]
struct Harmonics {
    /// (angular frequency rad/s, amplitude, phase)
    terms: Vec<(f64, f64, f64)>,
}

impl Harmonics {
    /// `spec`: (target frequency Hz, amplitude); each frequency is rounded to
    /// the nearest whole multiple of `1 / period` (at least 1).
    fn new(rng: &mut Stream, period: f64, spec: &[(f64, f64)]) -> Harmonics {
        let terms = spec
            .iter()
            .map(|&(f, a)| {
                let k = (f * period).round().max(1.0);
                (TAU * k / period, a, TAU * unit(rng.next_u64()))
            })
            .collect();
        Harmonics { terms }
    }

    fn eval(&self, t: f64) -> f64 {
        self.terms.iter().map(|&(w, a, p)| a * (w * t + p).sin()).sum()
    }
}

/// A rectangle with rounded corners, walked counter-clockwise from
/// `(x0 + r, y0)` heading +x, parameterised by arc length.
#[derive(Debug, Clone, Copy)]
pub struct RoundedRect {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
    pub r: f64,
}

impl RoundedRect {
    pub fn length(&self) -> f64 {
        2.0 * (self.x1 - self.x0 - 2.0 * self.r) + 2.0 * (self.y1 - self.y0 - 2.0 * self.r) + TAU * self.r
    }

    /// Point at arc length `s` (wrapped into one lap).
    pub fn point(&self, s: f64) -> DVec3 {
        let (lx, ly, r) = (self.x1 - self.x0 - 2.0 * self.r, self.y1 - self.y0 - 2.0 * self.r, self.r);
        let arc = PI * r / 2.0;
        let mut s = s.rem_euclid(self.length());
        let arc_at = |cx: f64, cy: f64, a0: f64, s: f64| {
            let a = a0 + if r > 0.0 { s / r } else { 0.0 };
            DVec3::new(cx + r * a.cos(), cy + r * a.sin(), 0.0)
        };
        let segs: [(f64, u8); 8] = [(lx, 0), (arc, 1), (ly, 2), (arc, 3), (lx, 4), (arc, 5), (ly, 6), (arc, 7)];
        for (len, id) in segs {
            if s <= len || id == 7 {
                let s = s.min(len);
                return match id {
                    0 => DVec3::new(self.x0 + r + s, self.y0, 0.0),
                    1 => arc_at(self.x1 - r, self.y0 + r, -PI / 2.0, s),
                    2 => DVec3::new(self.x1, self.y0 + r + s, 0.0),
                    3 => arc_at(self.x1 - r, self.y1 - r, 0.0, s),
                    4 => DVec3::new(self.x1 - r - s, self.y1, 0.0),
                    5 => arc_at(self.x0 + r, self.y1 - r, PI / 2.0, s),
                    6 => DVec3::new(self.x0, self.y1 - r - s, 0.0),
                    _ => arc_at(self.x0 + r, self.y0 + r, PI, s),
                };
            }
            s -= len;
        }
        DVec3::new(self.x0 + r, self.y0, 0.0)
    }
}

#[derive(Debug, Clone)]
enum Path {
    Static(Pose),
    /// Ellipse around the room centre, looking towards the centre plus a
    /// slowly swinging offset.
    RoomLoop {
        radii: (f64, f64),
        height: f64,
        phase: Harmonics,
        look: Harmonics,
    },
    /// Walking the corridor centre line, looking along it.
    Corridor {
        rect: RoundedRect,
        height: f64,
        start: f64,
        speed: Harmonics,
    },
}

/// A camera path; see the module docs.
#[derive(Debug, Clone)]
pub struct Trajectory {
    path: Path,
    duration: f64,
    /// Offsets (m): room: world x, y, z; corridor: lateral, vertical, (unused).
    pos: [Harmonics; 3],
    /// Yaw, pitch, roll offsets (rad).
    rot: [Harmonics; 3],
    base_pitch: f64,
}

/// Room loop period (s); at 20 Hz the default room sequence has 401 frames.
pub const ROOM_LOOP_SECONDS: f64 = 20.0;
/// Nominal corridor walking speed (m/s); the period is rounded to whole
/// seconds, so the actual mean speed differs slightly.
pub const WALK_SPEED: f64 = 1.0;
/// Camera height above the floor (m) in the building.
pub const EYE_HEIGHT: f64 = 1.5;

const DEG: f64 = PI / 180.0;

impl Trajectory {
    /// A camera that does not move (duration 0).
    pub fn fixed(pose: Pose) -> Trajectory {
        Trajectory {
            path: Path::Static(pose),
            duration: 0.0,
            pos: Default::default(),
            rot: Default::default(),
            base_pitch: 0.0,
        }
    }

    /// One loop around the room of [`crate::builders::room`]: an ellipse with
    /// radii 1.5 m x 1.0 m at 1.45 m height in 20 s, looking at the centre
    /// with a +-20 degree swing, pitched 11 degrees down, with wobble of a
    /// few cm and degrees.
    pub fn room_loop(seed: u64) -> Trajectory {
        let t = ROOM_LOOP_SECONDS;
        let mut rng = Stream::new(seed, Purpose::Trajectory, 0);
        let pos_spec = [(0.12, 0.04), (0.35, 0.015), (1.1, 0.003), (2.3, 0.0015)];
        let rot_spec = [(0.12, 1.5 * DEG), (0.35, 0.8 * DEG), (1.1, 0.25 * DEG), (2.3, 0.1 * DEG)];
        let pos = [
            Harmonics::new(&mut rng, t, &pos_spec),
            Harmonics::new(&mut rng, t, &pos_spec),
            Harmonics::new(&mut rng, t, &pos_spec[1..]),
        ];
        let rot = [
            Harmonics::new(&mut rng, t, &rot_spec),
            Harmonics::new(&mut rng, t, &rot_spec),
            Harmonics::new(&mut rng, t, &rot_spec),
        ];
        let phase = Harmonics::new(&mut rng, t, &[(2.0 / t, 0.15)]);
        let look = Harmonics::new(&mut rng, t, &[(2.0 / t, 0.35), (5.0 / t, 0.08)]);
        Trajectory {
            path: Path::RoomLoop { radii: (1.5, 1.0), height: 1.45, phase, look },
            duration: t,
            pos,
            rot,
            base_pitch: -0.2,
        }
    }

    /// One lap of the corridor of [`crate::builders::building`] along its
    /// centre line (a 22 m x 14 m rectangle with 1 m corner radius, 70.3 m),
    /// counter-clockwise from (6, 1), at about 1 m/s with a small speed
    /// variation, looking ahead (along the chord from 0.5 m behind to 1 m
    /// ahead, so turns start before the corner) with walking bob and head
    /// wobble.
    pub fn corridor_loop(seed: u64) -> Trajectory {
        let half = CORRIDOR_WIDTH / 2.0;
        let rect = RoundedRect { x0: half, y0: half, x1: BUILDING_SIZE.0 - half, y1: BUILDING_SIZE.1 - half, r: 1.0 };
        let t = (rect.length() / WALK_SPEED).round().max(1.0);
        let mut rng = Stream::new(seed, Purpose::Trajectory, 1);
        let pos = [
            Harmonics::new(&mut rng, t, &[(0.07, 0.06), (0.9, 0.01)]),
            Harmonics::new(&mut rng, t, &[(0.1, 0.03), (1.8, 0.012)]),
            Harmonics::default(),
        ];
        let rot = [
            Harmonics::new(&mut rng, t, &[(0.1, 3.0 * DEG), (0.4, 1.0 * DEG), (1.8, 0.2 * DEG)]),
            Harmonics::new(&mut rng, t, &[(0.08, 2.0 * DEG), (0.5, 0.8 * DEG), (1.8, 0.3 * DEG)]),
            Harmonics::new(&mut rng, t, &[(0.1, 1.0 * DEG), (0.9, 0.4 * DEG)]),
        ];
        let speed = Harmonics::new(&mut rng, t, &[(0.05, 0.4), (0.13, 0.15)]);
        Trajectory {
            path: Path::Corridor { rect, height: EYE_HEIGHT, start: 4.0, speed },
            duration: t,
            pos,
            rot,
            base_pitch: -0.05,
        }
    }

    /// Period (s); 0 for a fixed camera.
    pub fn duration(&self) -> f64 {
        self.duration
    }

    /// World-from-camera pose at time `t` (s); periodic in `duration`.
    pub fn pose_at(&self, t: f64) -> Pose {
        let tt = if self.duration > 0.0 { t.rem_euclid(self.duration) } else { 0.0 };
        let (yaw_w, pitch_w, roll_w) = (self.rot[0].eval(tt), self.rot[1].eval(tt), self.rot[2].eval(tt));
        match &self.path {
            Path::Static(p) => *p,
            Path::RoomLoop { radii, height, phase, look } => {
                let phi = TAU * tt / self.duration + phase.eval(tt);
                let p = DVec3::new(
                    radii.0 * phi.cos() + self.pos[0].eval(tt),
                    radii.1 * phi.sin() + self.pos[1].eval(tt),
                    height + self.pos[2].eval(tt),
                );
                let yaw = (-p.y).atan2(-p.x) + look.eval(tt) + yaw_w;
                Pose::new(camera_rotation(yaw, self.base_pitch + pitch_w, roll_w), p)
            }
            Path::Corridor { rect, height, start, speed } => {
                let s = start + rect.length() * tt / self.duration + speed.eval(tt);
                let c = rect.point(s);
                let ahead = rect.point(s + 1.0) - rect.point(s - 0.5);
                let heading = ahead.y.atan2(ahead.x);
                let lateral = DVec3::new(-heading.sin(), heading.cos(), 0.0);
                let p = c + lateral * self.pos[0].eval(tt) + DVec3::new(0.0, 0.0, height + self.pos[1].eval(tt));
                Pose::new(camera_rotation(heading + yaw_w, self.base_pitch + pitch_w, roll_w), p)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_axes() {
        let q = camera_rotation(0.0, 0.0, 0.0);
        assert!((q * DVec3::Z - DVec3::X).length() < 1e-12);
        assert!((q * DVec3::X - DVec3::NEG_Y).length() < 1e-12);
        assert!((q * DVec3::Y - DVec3::NEG_Z).length() < 1e-12);
        let q = camera_rotation(PI / 2.0, 0.3, 0.0);
        let f = q * DVec3::Z;
        assert!(f.z > 0.29 && f.y > 0.9, "{f}");
    }

    #[test]
    fn rounded_rect_is_continuous() {
        let r = RoundedRect { x0: 1.0, y0: 1.0, x1: 23.0, y1: 15.0, r: 1.0 };
        let n = 10_000;
        let l = r.length();
        let mut len = 0.0;
        for i in 0..n {
            let a = r.point(l * i as f64 / n as f64);
            let b = r.point(l * (i + 1) as f64 / n as f64);
            assert!((a - b).length() < 1.01 * l / n as f64);
            len += (a - b).length();
        }
        assert!((len - l).abs() < 1e-3, "{len} {l}");
    }
}
