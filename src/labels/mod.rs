//! Semantic labels in the paper's nine classes (§3.3): the classes and their re-matching
//! hierarchy, the style image's labels ([`style`]), and the label sources of a scene's 3D
//! semantic texture ([`scene`]).

pub mod scene;
pub mod style;

/// The semantic classes of the label textures (the ids are the texel values).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[repr(u8)]
pub enum Class {
    /// Sky and the background of rendered views; it has no semantic style term of its own.
    Sky = 0,
    /// Walls, roofs and other built structure; the re-match of windows (and so of lights).
    Building = 1,
    /// Window glass and frames; re-matched to building.
    Window = 2,
    /// Roads, sidewalks and other paved ground; the re-match of people and cars.
    Road = 3,
    /// People; re-matched to road.
    Person = 4,
    /// Trees, grass and other vegetation; no parent (a missing one takes the whole image).
    Plant = 5,
    /// Cars and other vehicles; re-matched to road.
    Car = 6,
    /// Rivers, canals, lakes and the sea; no parent (a missing one takes the whole image).
    Water = 7,
    /// Street lamps and other lit things; re-matched to window, then building.
    Lights = 8,
}

impl Class {
    /// The nine classes in id order, so `ALL[id]` is the class of id `id`.
    pub const ALL: [Class; 9] = [
        Class::Sky,
        Class::Building,
        Class::Window,
        Class::Road,
        Class::Person,
        Class::Plant,
        Class::Car,
        Class::Water,
        Class::Lights,
    ];

    /// Lower-case name, as class maps, reports and `asset.extras.stylecity_semantic_classes`
    /// spell it.
    pub fn name(self) -> &'static str {
        match self {
            Class::Sky => "sky",
            Class::Building => "building",
            Class::Window => "window",
            Class::Road => "road",
            Class::Person => "person",
            Class::Plant => "plant",
            Class::Car => "car",
            Class::Water => "water",
            Class::Lights => "lights",
        }
    }

    /// The class of a label texel value, if it is one.
    pub fn from_id(id: u8) -> Option<Class> {
        Class::ALL.get(id as usize).copied()
    }
}

impl Class {
    /// The class a missing class is re-matched to (DESIGN.md: lights → window → building;
    /// person, car → road); `None` means the whole image.
    pub fn parent(self) -> Option<Class> {
        match self {
            Class::Lights => Some(Class::Window),
            Class::Window => Some(Class::Building),
            Class::Person | Class::Car => Some(Class::Road),
            _ => None,
        }
    }

    /// The first of `self`, its parent, its parent's parent … for which `present` holds; `None`
    /// when none does (then the whole image stands in).
    pub fn rematch(self, present: impl Fn(Class) -> bool) -> Option<Class> {
        let mut at = Some(self);
        while let Some(c) = at {
            if present(c) {
                return Some(c);
            }
            at = c.parent();
        }
        None
    }

    /// The colour of the class in label previews.
    pub fn colour(self) -> [u8; 3] {
        match self {
            Class::Sky => [135, 206, 235],
            Class::Building => [190, 120, 80],
            Class::Window => [50, 110, 220],
            Class::Road => [120, 120, 120],
            Class::Person => [220, 30, 70],
            Class::Plant => [40, 170, 40],
            Class::Car => [250, 160, 20],
            Class::Water => [0, 60, 140],
            Class::Lights => [255, 240, 60],
        }
    }

    /// The class a material, node or metadata class name speaks of, if any: the words of the
    /// name (split at non-letters and lower-to-upper case changes, compared without case and
    /// without a plural s) looked up in [`NAME_TABLE`], the first listed class winning, so that
    /// "WindowFrame_wall" is a window and "street_lamp" lights.
    pub fn from_name(name: &str) -> Option<Class> {
        let words = words(name);
        NAME_TABLE.iter().find_map(|(class, names)| {
            let hit = words.iter().any(|w| {
                let singular = w.strip_suffix('s').unwrap_or(w);
                names.contains(&w.as_str()) || names.contains(&singular)
            });
            hit.then_some(*class)
        })
    }
}

/// The words that name each class, most specific class first (a name with words of two classes
/// takes the first). Used for `EXT_structural_metadata` class values and for material and node
/// names.
pub const NAME_TABLE: [(Class, &[&str]); 9] = [
    (
        Class::Lights,
        &[
            "light",
            "lights",
            "lamp",
            "streetlight",
            "lantern",
            "neon",
            "sign",
            "signage",
        ],
    ),
    (
        Class::Window,
        &["window", "glass", "glazing", "pane", "windowpane"],
    ),
    (
        Class::Person,
        &[
            "person",
            "people",
            "pedestrian",
            "human",
            "man",
            "woman",
            "figure",
        ],
    ),
    (
        Class::Car,
        &[
            "car",
            "vehicle",
            "truck",
            "bus",
            "van",
            "automobile",
            "taxi",
        ],
    ),
    (
        Class::Plant,
        &[
            "plant",
            "tree",
            "vegetation",
            "grass",
            "foliage",
            "leaf",
            "leaves",
            "bush",
            "shrub",
            "hedge",
            "lawn",
        ],
    ),
    (
        Class::Water,
        &["water", "river", "canal", "sea", "lake", "pond", "pool"],
    ),
    (
        Class::Road,
        &[
            "road",
            "street",
            "asphalt",
            "sidewalk",
            "pavement",
            "ground",
            "terrain",
            "floor",
            "path",
            "parking",
            "cobble",
            "cobblestone",
            "kerb",
            "curb",
            "plaza",
            "square",
        ],
    ),
    (
        Class::Building,
        &[
            "building", "wall", "facade", "roof", "house", "brick", "concrete", "door", "balcony",
            "chimney",
        ],
    ),
    (Class::Sky, &["sky"]),
];

/// The lower-case words of a name: runs of letters, split where a lower-case letter is followed
/// by an upper-case one.
fn words(name: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut prev_lower = false;
    let mut current = String::new();
    for ch in name.chars() {
        let letter = ch.is_alphabetic();
        let boundary = !letter || (prev_lower && ch.is_uppercase());
        if boundary && !current.is_empty() {
            out.push(std::mem::take(&mut current));
        }
        if letter {
            current.extend(ch.to_lowercase());
        }
        prev_lower = ch.is_lowercase();
    }
    if !current.is_empty() {
        out.push(current);
    }
    out
}

/// Each pixel's class in a rendered view: the commonest class among its samples that hit
/// geometry (the lower id on a tie), sky where none did.
pub fn pixel_labels(g: &crate::render::GBuffer) -> Vec<u8> {
    let k = g.samples as usize;
    let coverage = g.coverage();
    g.semantic
        .chunks(k)
        .zip(&coverage)
        .zip(g.region.chunks(k))
        .map(|((classes, &cov), regions)| {
            if cov == 0.0 {
                return Class::Sky as u8;
            }
            let mut counts = [0u32; 256];
            for (&c, &r) in classes.iter().zip(regions) {
                if r != crate::render::BACKGROUND {
                    counts[c as usize] += 1;
                }
            }
            let best = (0..256).max_by_key(|&c| (counts[c], std::cmp::Reverse(c)));
            best.unwrap_or(0) as u8
        })
        .collect()
}

/// HSV hue (degrees) and saturation of an RGB colour.
pub(crate) fn hue_sat([r, g, b]: [f32; 3]) -> (f32, f32) {
    let (max, min) = (r.max(g).max(b), r.min(g).min(b));
    let d = max - min;
    let sat = if max > 0.0 { d / max } else { 0.0 };
    if d <= 0.0 {
        return (0.0, sat);
    }
    let hue = if max == r {
        60.0 * ((g - b) / d).rem_euclid(6.0)
    } else if max == g {
        60.0 * ((b - r) / d + 2.0)
    } else {
        60.0 * ((r - g) / d + 4.0)
    };
    (hue, sat)
}

/// A label image (one class id per pixel) as the classes' preview colours.
pub fn colourise(labels: &image::GrayImage) -> image::RgbImage {
    image::RgbImage::from_fn(labels.width(), labels.height(), |x, y| {
        let id = labels.get_pixel(x, y).0[0];
        image::Rgb(Class::from_id(id).map_or([255, 0, 255], Class::colour))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_classes_climb_the_hierarchy() {
        let only = |set: &'static [Class]| move |c: Class| set.contains(&c);
        assert_eq!(
            Class::Lights.rematch(only(&[Class::Building])),
            Some(Class::Building)
        );
        assert_eq!(
            Class::Lights.rematch(only(&[Class::Window, Class::Building])),
            Some(Class::Window)
        );
        assert_eq!(Class::Car.rematch(only(&[Class::Road])), Some(Class::Road));
        assert_eq!(Class::Person.rematch(only(&[Class::Building])), None);
        assert_eq!(Class::Water.rematch(only(&[Class::Road])), None);
        assert_eq!(
            Class::Plant.rematch(only(&[Class::Plant])),
            Some(Class::Plant)
        );
    }

    #[test]
    fn names_map_to_classes() {
        for (name, class) in [
            ("WindowFrame_wall", Some(Class::Window)),
            ("street_lamp.001", Some(Class::Lights)),
            ("Trees", Some(Class::Plant)),
            ("RoofTiles", Some(Class::Building)),
            ("CesiumMilkTruck", Some(Class::Car)),
            ("canal", Some(Class::Water)),
            ("Sidewalk-2", Some(Class::Road)),
            ("Material_0", None),
            ("carpet", None),
        ] {
            assert_eq!(Class::from_name(name), class, "{name}");
        }
    }
}
