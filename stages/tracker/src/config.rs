//! `[stages.tracker]`, parsed: the section as written (every key optional
//! but `kind`) becomes the settings of its kind, or an error that names the
//! key. A key that another kind reads is refused rather than ignored, so a
//! setting never silently does nothing; values are checked here, once, and
//! the trajectory file is read here, once.

use crate::drift::DriftModel;
use crate::kinds::rgbd::RgbdConfig;
use crate::kinds::trajectory::PoseFile;
use newton_dataflow::InvalidKey;
use serde::Deserialize;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackerKind {
    /// Poses from the data set's ground truth, optionally drifted.
    Groundtruth,
    /// Poses from another system's TUM trajectory file.
    Trajectory,
    /// The built-in tracker: dense RGB-D odometry with loop closure.
    Rgbd,
    /// Another process publishes `external/keyframe` and `external/poses`
    /// (see `newton_msgs::topics::EXTERNAL`); this stage validates and forwards them.
    External,
}

impl TrackerKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            TrackerKind::Groundtruth => "groundtruth",
            TrackerKind::Trajectory => "trajectory",
            TrackerKind::Rgbd => "rgbd",
            TrackerKind::External => "external",
        }
    }

    /// Whether this kind reads `key`.
    fn reads(self, key: &str) -> bool {
        let groups: &[&[&str]] = match self {
            TrackerKind::Groundtruth => &[KEYFRAMING_KEYS, LOOP_KEYS, DRIFT_KEYS],
            TrackerKind::Trajectory => &[KEYFRAMING_KEYS, TRAJECTORY_KEYS],
            TrackerKind::Rgbd => &[KEYFRAMING_KEYS, LOOP_KEYS, RGBD_KEYS],
            TrackerKind::External => &[],
        };
        groups.iter().any(|g| g.contains(&key))
    }
}

const KINDS: [TrackerKind; 4] =
    [TrackerKind::Groundtruth, TrackerKind::Trajectory, TrackerKind::Rgbd, TrackerKind::External];

/// The keys each kind reads (besides `kind`), in groups.
const KEYFRAMING_KEYS: &[&str] =
    &["keyframe_translation", "keyframe_rotation_deg", "covisibility_min", "covisibility_stride", "depth_tolerance"];
const LOOP_KEYS: &[&str] = &["loop_closure", "loop_radius", "loop_min_gap"];
const DRIFT_KEYS: &[&str] = &["seed", "drift_translation", "drift_rotation_deg"];
const TRAJECTORY_KEYS: &[&str] = &["trajectory_path", "max_dt"];
const RGBD_KEYS: &[&str] = &[
    "loop_radius_per_metre",
    "keyframe_min_inliers",
    "loop_min_inliers",
    "loop_max_photometric",
    "pyramid_levels",
    "odometry_max_depth",
    "pose_graph_edges",
    "pose_graph_min_inliers",
    "reuse_keyframes",
];

/// The tracker's settings: one variant per kind, holding only what that
/// kind reads, every value checked.
#[derive(Debug, Clone, Deserialize)]
#[serde(try_from = "TrackerSection")]
pub enum TrackerConfig {
    Groundtruth(GroundtruthConfig),
    Trajectory(TrajectoryConfig),
    Rgbd(RgbdConfig),
    External,
}

impl TrackerConfig {
    pub fn kind(&self) -> TrackerKind {
        match self {
            TrackerConfig::Groundtruth(_) => TrackerKind::Groundtruth,
            TrackerConfig::Trajectory(_) => TrackerKind::Trajectory,
            TrackerConfig::Rgbd(_) => TrackerKind::Rgbd,
            TrackerConfig::External => TrackerKind::External,
        }
    }

    /// Whether the tracker closes loops (found and verified for `rgbd`,
    /// simulated for `groundtruth`).
    pub fn closes_loops(&self) -> bool {
        match self {
            TrackerConfig::Groundtruth(g) => g.loops.is_some(),
            TrackerConfig::Rgbd(r) => r.loop_closure,
            TrackerConfig::Trajectory(_) | TrackerConfig::External => false,
        }
    }
}

/// Keyframe selection and covisibility, read alike by every kind that
/// tracks frames (`rgbd` holds one in [`RgbdConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframing {
    /// A frame becomes a keyframe once it moved this far (m) from the last
    /// one (`keyframe_translation`)...
    pub translation: f64,
    /// ...or turned this much (degrees; `keyframe_rotation_deg`).
    pub rotation_deg: f64,
    /// Keyframes overlapping less than this fraction are not covisible.
    pub covisibility_min: f64,
    /// Pixel step of the depth samples used for covisibility.
    pub covisibility_stride: u32,
    /// Relative depth difference under which a reprojected point agrees.
    pub depth_tolerance: f64,
}

impl Default for Keyframing {
    fn default() -> Self {
        Keyframing {
            translation: 0.1,
            rotation_deg: 10.0,
            covisibility_min: 0.05,
            covisibility_stride: 8,
            depth_tolerance: 0.1,
        }
    }
}

/// Where a return to an old keyframe is looked for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopSearch {
    /// Distance (m) to an old keyframe that counts as a return
    /// (`loop_radius`).
    pub radius: f64,
    /// The old keyframe is at least this many keyframes back, and as many
    /// keyframes have passed since the last closure (`loop_min_gap`).
    pub min_gap: u64,
}

impl Default for LoopSearch {
    fn default() -> Self {
        LoopSearch { radius: 0.5, min_gap: 30 }
    }
}

/// Kind `groundtruth`.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundtruthConfig {
    pub keyframing: Keyframing,
    /// Seeds the simulated drift's counter-based random numbers.
    pub seed: u64,
    /// Translation drift: m of error std per axis after one metre
    /// travelled (random walk); 0 = none.
    pub drift_translation: f64,
    /// Rotation drift: degrees of error std per axis after one metre
    /// travelled; 0 = none.
    pub drift_rotation_deg: f64,
    /// Simulated loop closure (`loop_closure = true`; off by default).
    pub loops: Option<LoopSearch>,
}

impl Default for GroundtruthConfig {
    fn default() -> Self {
        GroundtruthConfig {
            keyframing: Keyframing::default(),
            seed: 1,
            drift_translation: 0.0,
            drift_rotation_deg: 0.0,
            loops: None,
        }
    }
}

impl GroundtruthConfig {
    pub(crate) fn drift(&self) -> DriftModel {
        DriftModel { translation: self.drift_translation, rotation: self.drift_rotation_deg.to_radians() }
    }
}

/// Kind `trajectory`: the file is read when the configuration is parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryConfig {
    pub keyframing: Keyframing,
    /// The TUM file (`timestamp tx ty tz qx qy qz qw`), as given.
    pub path: PathBuf,
    /// Its poses, associated to frames within `max_dt` seconds.
    pub poses: PoseFile,
}

impl TrajectoryConfig {
    /// Reads `path`; the error names `trajectory_path` and says what is wrong.
    pub fn load(keyframing: Keyframing, path: PathBuf, max_dt: f64) -> Result<TrajectoryConfig, InvalidKey> {
        let poses = PoseFile::load(&path, max_dt).map_err(|why| key_error("trajectory_path", why))?;
        Ok(TrajectoryConfig { keyframing, path, poses })
    }
}

impl Default for RgbdConfig {
    fn default() -> Self {
        let k = Keyframing::default();
        let l = LoopSearch::default();
        RgbdConfig {
            keyframing: k,
            keyframe_min_inliers: 0.6,
            loop_closure: true,
            loop_radius: l.radius,
            loop_radius_per_metre: 0.02,
            loop_min_gap: l.min_gap as usize,
            loop_min_inliers: 0.6,
            loop_max_photometric: 0.06,
            pyramid_levels: 3,
            odometry_max_depth: 4.0,
            pose_graph_edges: 3,
            pose_graph_min_inliers: 0.4,
            reuse_keyframes: true,
        }
    }
}

/// `[stages.tracker]` as written: `kind` and whichever keys are set.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrackerSection {
    kind: TrackerKind,
    keyframe_translation: Option<f64>,
    keyframe_rotation_deg: Option<f64>,
    covisibility_min: Option<f64>,
    covisibility_stride: Option<u32>,
    depth_tolerance: Option<f64>,
    seed: Option<u64>,
    drift_translation: Option<f64>,
    drift_rotation_deg: Option<f64>,
    loop_closure: Option<bool>,
    loop_radius: Option<f64>,
    loop_radius_per_metre: Option<f64>,
    loop_min_gap: Option<u64>,
    trajectory_path: Option<PathBuf>,
    max_dt: Option<f64>,
    keyframe_min_inliers: Option<f64>,
    loop_min_inliers: Option<f64>,
    loop_max_photometric: Option<f64>,
    pyramid_levels: Option<usize>,
    odometry_max_depth: Option<f64>,
    pose_graph_edges: Option<usize>,
    pose_graph_min_inliers: Option<f64>,
    reuse_keyframes: Option<bool>,
}

impl TrackerSection {
    /// The keys that are set.
    fn set_keys(&self) -> Vec<&'static str> {
        let s = self;
        [
            ("keyframe_translation", s.keyframe_translation.is_some()),
            ("keyframe_rotation_deg", s.keyframe_rotation_deg.is_some()),
            ("covisibility_min", s.covisibility_min.is_some()),
            ("covisibility_stride", s.covisibility_stride.is_some()),
            ("depth_tolerance", s.depth_tolerance.is_some()),
            ("seed", s.seed.is_some()),
            ("drift_translation", s.drift_translation.is_some()),
            ("drift_rotation_deg", s.drift_rotation_deg.is_some()),
            ("loop_closure", s.loop_closure.is_some()),
            ("loop_radius", s.loop_radius.is_some()),
            ("loop_radius_per_metre", s.loop_radius_per_metre.is_some()),
            ("loop_min_gap", s.loop_min_gap.is_some()),
            ("trajectory_path", s.trajectory_path.is_some()),
            ("max_dt", s.max_dt.is_some()),
            ("keyframe_min_inliers", s.keyframe_min_inliers.is_some()),
            ("loop_min_inliers", s.loop_min_inliers.is_some()),
            ("loop_max_photometric", s.loop_max_photometric.is_some()),
            ("pyramid_levels", s.pyramid_levels.is_some()),
            ("odometry_max_depth", s.odometry_max_depth.is_some()),
            ("pose_graph_edges", s.pose_graph_edges.is_some()),
            ("pose_graph_min_inliers", s.pose_graph_min_inliers.is_some()),
            ("reuse_keyframes", s.reuse_keyframes.is_some()),
        ]
        .into_iter()
        .filter_map(|(k, set)| set.then_some(k))
        .collect()
    }

    /// Refuses a key this section's kind does not read, saying which kinds do.
    fn only_keys_of_its_kind(&self) -> Result<(), InvalidKey> {
        let kind = self.kind;
        let Some(key) = self.set_keys().into_iter().find(|k| !kind.reads(k)) else { return Ok(()) };
        let readers: Vec<&str> = KINDS.iter().filter(|k| k.reads(key)).map(|k| k.as_str()).collect();
        Err(InvalidKey::not_read_by(format!("stages.tracker.{key}"), kind.as_str(), &readers))
    }

    fn keyframing(&self) -> Result<Keyframing, InvalidKey> {
        let d = Keyframing::default();
        let k = Keyframing {
            translation: self.keyframe_translation.unwrap_or(d.translation),
            rotation_deg: self.keyframe_rotation_deg.unwrap_or(d.rotation_deg),
            covisibility_min: self.covisibility_min.unwrap_or(d.covisibility_min),
            covisibility_stride: self.covisibility_stride.unwrap_or(d.covisibility_stride),
            depth_tolerance: self.depth_tolerance.unwrap_or(d.depth_tolerance),
        };
        check(k.translation >= 0.0, "keyframe_translation", "must be a distance in metres, 0 or more")?;
        check(k.rotation_deg >= 0.0, "keyframe_rotation_deg", "must be an angle in degrees, 0 or more")?;
        check(fraction(k.covisibility_min), "covisibility_min", "must be a fraction in [0, 1]")?;
        check(k.covisibility_stride > 0, "covisibility_stride", "must be at least 1")?;
        check(k.depth_tolerance > 0.0, "depth_tolerance", "must be positive")?;
        Ok(k)
    }

    fn loop_search(&self) -> Result<LoopSearch, InvalidKey> {
        let d = LoopSearch::default();
        let l = LoopSearch {
            radius: self.loop_radius.unwrap_or(d.radius),
            min_gap: self.loop_min_gap.unwrap_or(d.min_gap),
        };
        check(l.radius.is_finite() && l.radius > 0.0, "loop_radius", "must be a positive distance in metres")?;
        check(l.min_gap > 0, "loop_min_gap", "must be at least 1 keyframe")?;
        Ok(l)
    }

    fn groundtruth(&self) -> Result<GroundtruthConfig, InvalidKey> {
        let d = GroundtruthConfig::default();
        let g = GroundtruthConfig {
            keyframing: self.keyframing()?,
            seed: self.seed.unwrap_or(d.seed),
            drift_translation: self.drift_translation.unwrap_or(0.0),
            drift_rotation_deg: self.drift_rotation_deg.unwrap_or(0.0),
            loops: if self.loop_closure.unwrap_or(false) { Some(self.loop_search()?) } else { None },
        };
        let drift = |v: f64| v.is_finite() && v >= 0.0;
        check(
            drift(g.drift_translation),
            "drift_translation",
            "must be metres of error per metre travelled, 0 (off) or more",
        )?;
        check(
            drift(g.drift_rotation_deg),
            "drift_rotation_deg",
            "must be degrees of error per metre travelled, 0 (off) or more",
        )?;
        Ok(g)
    }

    fn trajectory(&self) -> Result<TrajectoryConfig, InvalidKey> {
        let keyframing = self.keyframing()?;
        let max_dt = self.max_dt.unwrap_or(0.02);
        check(max_dt.is_finite() && max_dt >= 0.0, "max_dt", "must be a time difference in seconds, 0 or more")?;
        let Some(path) = self.trajectory_path.clone() else {
            return Err(key_error(
                "trajectory_path",
                "the trajectory tracker needs a TUM trajectory file (`timestamp tx ty tz qx qy qz qw` per line)",
            ));
        };
        TrajectoryConfig::load(keyframing, path, max_dt)
    }

    fn rgbd(&self) -> Result<RgbdConfig, InvalidKey> {
        let (k, l, d) = (self.keyframing()?, self.loop_search()?, RgbdConfig::default());
        let r = RgbdConfig {
            keyframing: k,
            keyframe_min_inliers: self.keyframe_min_inliers.unwrap_or(d.keyframe_min_inliers),
            loop_closure: self.loop_closure.unwrap_or(d.loop_closure),
            loop_radius: l.radius,
            loop_radius_per_metre: self.loop_radius_per_metre.unwrap_or(d.loop_radius_per_metre),
            loop_min_gap: usize::try_from(l.min_gap).unwrap_or(usize::MAX),
            loop_min_inliers: self.loop_min_inliers.unwrap_or(d.loop_min_inliers),
            loop_max_photometric: self.loop_max_photometric.unwrap_or(d.loop_max_photometric),
            pyramid_levels: self.pyramid_levels.unwrap_or(d.pyramid_levels),
            odometry_max_depth: self.odometry_max_depth.unwrap_or(d.odometry_max_depth),
            pose_graph_edges: self.pose_graph_edges.unwrap_or(d.pose_graph_edges),
            pose_graph_min_inliers: self.pose_graph_min_inliers.unwrap_or(d.pose_graph_min_inliers),
            reuse_keyframes: self.reuse_keyframes.unwrap_or(d.reuse_keyframes),
        };
        check(
            r.loop_radius_per_metre.is_finite() && r.loop_radius_per_metre >= 0.0,
            "loop_radius_per_metre",
            "must be metres of radius per metre travelled, 0 (fixed radius) or more",
        )?;
        check(
            r.odometry_max_depth.is_finite() && r.odometry_max_depth > 0.0,
            "odometry_max_depth",
            "must be a positive depth in metres",
        )?;
        check(
            r.pose_graph_edges <= 16,
            "pose_graph_edges",
            "must be 0 (the odometry chain alone) to 16 edges a keyframe",
        )?;
        for (key, v) in [
            ("keyframe_min_inliers", r.keyframe_min_inliers),
            ("loop_min_inliers", r.loop_min_inliers),
            ("pose_graph_min_inliers", r.pose_graph_min_inliers),
        ] {
            check(fraction(v), key, "must be a fraction in [0, 1]")?;
        }
        check(
            r.loop_max_photometric.is_finite() && r.loop_max_photometric > 0.0,
            "loop_max_photometric",
            "must be a positive RMS in grey levels of [0, 1]",
        )?;
        check((1..=6).contains(&r.pyramid_levels), "pyramid_levels", "must be 1 to 6")?;
        Ok(r)
    }
}

impl TryFrom<TrackerSection> for TrackerConfig {
    type Error = InvalidKey;

    fn try_from(s: TrackerSection) -> Result<Self, InvalidKey> {
        s.only_keys_of_its_kind()?;
        Ok(match s.kind {
            TrackerKind::Groundtruth => TrackerConfig::Groundtruth(s.groundtruth()?),
            TrackerKind::Trajectory => TrackerConfig::Trajectory(s.trajectory()?),
            TrackerKind::Rgbd => TrackerConfig::Rgbd(s.rgbd()?),
            TrackerKind::External => TrackerConfig::External,
        })
    }
}

fn key_error(key: &str, why: impl Into<String>) -> InvalidKey {
    InvalidKey::new(format!("stages.tracker.{key}"), why)
}

/// `Ok` when `ok` (false for NaN comparisons too), else the key's error.
fn check(ok: bool, key: &str, why: &str) -> Result<(), InvalidKey> {
    if ok {
        Ok(())
    } else {
        Err(key_error(key, why))
    }
}

fn fraction(v: f64) -> bool {
    (0.0..=1.0).contains(&v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The section's fields (named in `set_keys`) and the kinds' key
    /// groups are two lists: they must name the same keys, each read by
    /// some kind.
    #[test]
    fn every_key_of_the_section_is_read_by_some_kind() {
        let all: TrackerSection = serde_json::from_str(
            r#"{"kind": "rgbd", "keyframe_translation": 0.1, "keyframe_rotation_deg": 10.0,
                "covisibility_min": 0.05, "covisibility_stride": 8, "depth_tolerance": 0.1, "seed": 1,
                "drift_translation": 0.0, "drift_rotation_deg": 0.0, "loop_closure": true, "loop_radius": 0.5,
                "loop_radius_per_metre": 0.02, "loop_min_gap": 30, "trajectory_path": "t.txt", "max_dt": 0.02,
                "keyframe_min_inliers": 0.6, "loop_min_inliers": 0.6, "loop_max_photometric": 0.06,
                "pyramid_levels": 3, "odometry_max_depth": 4.0, "pose_graph_edges": 3,
                "pose_graph_min_inliers": 0.4, "reuse_keyframes": true}"#,
        )
        .unwrap();
        let mut set = all.set_keys();
        let mut grouped = [KEYFRAMING_KEYS, LOOP_KEYS, DRIFT_KEYS, TRAJECTORY_KEYS, RGBD_KEYS].concat();
        set.sort_unstable();
        grouped.sort_unstable();
        assert_eq!(set, grouped);
        for key in set {
            assert!(KINDS.iter().any(|k| k.reads(key)), "{key}");
        }
    }
}
