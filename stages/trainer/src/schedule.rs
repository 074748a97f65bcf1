//! The paper's training schedule: which models one iteration trains.
//!
//! Each iteration trains the two newest models that the latest training
//! keyframe trains (its primary model and the older covisible ones), plus
//! one other model chosen at random, so older parts of the map keep being
//! refined. The random pick is a pure function of `(seed, iteration)`.

use newton_rng::{below, Purpose};

/// Models trained by global iteration `iteration`, ascending. `latest`: the
/// models of the latest training keyframe; `all`: every model, ascending.
pub fn models_to_train(latest: &[u64], all: &[u64], seed: u64, iteration: u64) -> Vec<u64> {
    let mut newest: Vec<u64> = latest.iter().copied().filter(|m| all.contains(m)).collect();
    newest.sort_unstable_by(|a, b| b.cmp(a));
    newest.dedup();
    newest.truncate(2);
    let rest: Vec<u64> = all.iter().copied().filter(|m| !newest.contains(m)).collect();
    if !rest.is_empty() {
        let pick = below(seed, Purpose::Schedule, [iteration], rest.len() as u64) as usize;
        newest.push(rest[pick]);
    }
    newest.sort_unstable();
    newest
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_newest_of_the_latest_keyframe_plus_one_other() {
        let all = [0, 1, 2, 3, 4];
        for it in 0..50 {
            let m = models_to_train(&[1, 3, 0], &all, 7, it);
            assert_eq!(m.len(), 3);
            assert!(m.contains(&3) && m.contains(&1), "{m:?}");
            assert!(!m.contains(&0) || m.iter().filter(|&&x| x == 0).count() == 1);
        }
        // Over many iterations the random pick visits every other model.
        let picked: std::collections::BTreeSet<u64> =
            (0..200).flat_map(|it| models_to_train(&[1, 3], &all, 7, it)).filter(|m| ![1, 3].contains(m)).collect();
        assert_eq!(picked.into_iter().collect::<Vec<_>>(), vec![0, 2, 4]);
    }

    #[test]
    fn one_model_trains_alone_and_the_pick_is_deterministic() {
        assert_eq!(models_to_train(&[0], &[0], 1, 5), vec![0]);
        assert_eq!(models_to_train(&[], &[0, 1], 1, 5), models_to_train(&[], &[0, 1], 1, 5));
        assert!(models_to_train(&[], &[], 1, 5).is_empty());
    }
}
