//! The classes' weights of the local semantic style loss L_ls (paper §3.3, Eq. 6):
//! `semantic_weight · Σ_k Σ_l mean_c (μ_c^k(F_l(z)) − μ_c^r(k)(F_l(ŝ)))² + (σ_c^k − σ_c^r(k))²`
//! (the convention of [`super`]: each squared norm a mean over the channels, features per unit
//! of the 0-1 image), where k runs over the classes of the view (sky excluded), l over the taps
//! where k has a term, and c over their channels; the statistics of class k weigh each
//! feature position by the view's mask times the share of its pixels labelled k (pooled like the
//! features, [`pool_mask2x2`]), and r(k) is the class of the style image that k is matched to:
//! k itself when the style has it, else the first of its ancestors that it has
//! ([`Class::rematch`]), else the whole style image less its sky. A class with less than
//! [`MIN_CLASS_WEIGHT`] at a tap (too small to survive the pools) has no term at that tap; a
//! style class is present only when it has that much at every style tap.
//!
//! These host-side weights are shared by [`super::PerceptualLoss::eval`] and its CPU
//! composition, so that both pick the same classes and the same matches.

use super::pool_mask2x2;
use crate::labels::Class;
use crate::vgg::net::Tap;

/// The least Σw (in feature positions) that a class needs at a tap to have statistics there.
pub const MIN_CLASS_WEIGHT: f64 = 1.0;

/// One class's weights after each pool of the network, with their sums.
#[derive(Clone, Debug)]
pub struct ClassMask {
    /// Class these weights are of (never sky).
    pub class: Class,
    /// Per level k (full resolution first, then after each 2×2 pool, indexed by `Tap::pools`):
    /// the row-major weights of the (w >> k)×(h >> k) positions and their sum Σw.
    pub levels: Vec<(Vec<f32>, f64)>,
}

impl ClassMask {
    /// The weights at `tap`, if the class has enough of them there.
    pub fn at(&self, tap: Tap) -> Option<&[f32]> {
        let (w, sum) = &self.levels[tap.pools() as usize];
        (*sum >= MIN_CLASS_WEIGHT).then_some(w.as_slice())
    }
}

/// The weights of `base` (1 everywhere without one) restricted to the pixels of each class
/// that `labels` (width×height class ids) holds, sky excluded, pooled `pools` times.
pub fn class_masks(
    labels: &[u8],
    base: Option<&[f32]>,
    width: usize,
    height: usize,
    pools: u32,
) -> Vec<ClassMask> {
    Class::ALL
        .into_iter()
        .filter(|&c| c != Class::Sky && labels.contains(&(c as u8)))
        .map(|class| {
            let weight = |p: usize| base.map_or(1.0, |b| b[p]);
            let m: Vec<f32> = (0..width * height)
                .map(|p| {
                    if labels[p] == class as u8 {
                        weight(p)
                    } else {
                        0.0
                    }
                })
                .collect();
            ClassMask {
                class,
                levels: pooled(m, width, height, pools),
            }
        })
        .collect()
}

/// The weight of the style image without its sky (`labels` width×height), pooled `pools` times.
pub fn without_sky(labels: &[u8], width: usize, height: usize, pools: u32) -> Vec<(Vec<f32>, f64)> {
    let m = labels
        .iter()
        .map(|&l| (l != Class::Sky as u8) as u32 as f32)
        .collect();
    pooled(m, width, height, pools)
}

/// `m` and its 2×2 poolings, each with its sum.
pub(crate) fn pooled(
    mut m: Vec<f32>,
    mut w: usize,
    mut h: usize,
    pools: u32,
) -> Vec<(Vec<f32>, f64)> {
    let mut levels = Vec::with_capacity(pools as usize + 1);
    for level in 0..=pools {
        if level > 0 {
            (m, w, h) = pool_mask2x2(&m, w, h);
        }
        let sum = m.iter().map(|&v| v as f64).sum();
        levels.push((m.clone(), sum));
    }
    levels
}

/// The style classes among `classes` that have statistics at every one of `taps`.
pub fn present(classes: &[ClassMask], taps: &[Tap]) -> Vec<Class> {
    classes
        .iter()
        .filter(|m| taps.iter().all(|&t| m.at(t).is_some()))
        .map(|m| m.class)
        .collect()
}

/// Checks a label image: `len` class ids of 0-8.
pub fn check_labels(labels: &[u8], len: usize, what: &str) -> Result<(), String> {
    if labels.len() != len {
        return Err(format!("{what} are {} ids; want {len}", labels.len()));
    }
    match labels.iter().find(|&&l| Class::from_id(l).is_none()) {
        Some(bad) => Err(format!("{what} hold class id {bad}; the classes are 0-8")),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn class_masks_pool_each_class_and_skip_the_sky() {
        // 4x2: sky, two building pixels, five road pixels (with a half-weight one).
        let labels = [0, 1, 1, 3, 3, 3, 3, 3];
        let base = [1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 1.0, 1.0];
        let masks = class_masks(&labels, Some(&base), 4, 2, 1);
        let classes: Vec<Class> = masks.iter().map(|m| m.class).collect();
        assert_eq!(classes, [Class::Building, Class::Road]);
        assert_eq!(masks[0].levels[0].1, 2.0);
        assert_eq!(masks[0].levels[1].0, [0.25, 0.25]);
        assert_eq!(masks[1].levels[1].0, [0.375, 0.75]);
        // Building has 0.5 after the pool: too little for a tap one pool down.
        assert!(masks[0].at(Tap::Relu1_1).is_some());
        assert!(masks[0].at(Tap::Relu2_1).is_none());
        assert!(masks[1].at(Tap::Relu2_1).is_some());
        assert_eq!(
            present(&masks, &[Tap::Relu1_1, Tap::Relu2_1]),
            [Class::Road]
        );
        let ground = without_sky(&labels, 4, 2, 1);
        assert_eq!(ground[0].1, 7.0);
        assert_eq!(ground[1].0, [0.75, 1.0]);
    }
}
