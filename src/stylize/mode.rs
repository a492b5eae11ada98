//! The two kinds of run the paper describes (§4, "Applications"): photorealistic restyling, the
//! main job, and non-photorealistic stylization with an artwork as the style.

use super::StylizeConfig;

/// What a run aims at; [`Mode::apply`] sets the settings the mode fixes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Mode {
    /// The main job: the field distilled from the textures, the paper's λ_c = 10, λ_gs = 1,
    /// λ_ls = 0.1, λ_pht = 1e-3.
    #[default]
    Photoreal,
    /// An artwork as the style: "we optimize texture without initialization and set
    /// λ_pht = 0, λ_gs = 10, λ_ls = 1" (paper, Applications). The field starts from its
    /// random initialisation, whose colour is a near-flat grey (grid entries within ±1e-4
    /// through a sigmoid), so the painting's palette is not fighting the photo's; only the
    /// content term at relu4_2 carries the city's structure over. The style patch bank is the
    /// whole painting alone: a painting's strokes and palette are spread over the canvas, and
    /// a crop of a few hundred pixels holds one patch of sky or one house.
    Artistic,
}

/// How the field starts the style stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Init {
    /// Distilled from the original textures (L_tex), until the PSNR target or the step budget.
    #[default]
    Distill,
    /// The field's seeded random initialisation, with no distillation.
    Random,
}

impl Mode {
    /// The mode's name as `--mode` spells it: `photoreal` or `artistic`.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Photoreal => "photoreal",
            Mode::Artistic => "artistic",
        }
    }

    /// `cfg` with the settings of this mode: the loss weights, the initialisation and the
    /// patch bank. The photoreal mode is the defaults, so it changes nothing.
    pub fn apply(self, cfg: StylizeConfig) -> StylizeConfig {
        match self {
            Mode::Photoreal => cfg,
            Mode::Artistic => StylizeConfig {
                photoreal_weight: 0.0,
                style_weight: 10.0,
                semantic_weight: 1.0,
                init: Init::Random,
                style_patches: 0,
                bake_detail: 0.0,
                ..cfg
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn artistic_is_the_papers_preset_and_photoreal_the_defaults() {
        let base = StylizeConfig::default();
        let art = Mode::Artistic.apply(base.clone());
        assert_eq!(
            (art.photoreal_weight, art.style_weight, art.semantic_weight),
            (0.0, 10.0, 1.0)
        );
        assert_eq!(art.content_weight, base.content_weight);
        assert_eq!(
            (art.init, art.style_patches, art.bake_detail),
            (Init::Random, 0, 0.0)
        );
        let photo = Mode::Photoreal.apply(base.clone());
        assert_eq!(format!("{photo:?}"), format!("{base:?}"));
        assert_eq!(base.init, Init::Distill);
    }
}
