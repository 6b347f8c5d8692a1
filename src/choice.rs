//! Choices a user names: the library's enums that a command line, a query string or a recipe picks by
//! name. Each lists its names and a line of help here, so a front end builds its parser from them
//! without the library depending on that front end. The choices a recipe makes for later stages (the
//! descriptors' storage, the encoder's arithmetic) are defined here, upstream of both.

use serde::{Deserialize, Serialize};

/// An enum whose values a user picks by name.
pub trait Choice: Copy + PartialEq + 'static {
    /// Every value, in the order help lists them.
    const ALL: &'static [Self];

    /// The value's name as a user writes it (lower case).
    fn name(self) -> &'static str;

    /// One line of help for the value, or "" for none.
    fn help(self) -> &'static str {
        ""
    }

    /// The value named `name`, if any.
    fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|c| c.name() == name)
    }
}

/// Implements [`Choice`] and `Display` (the name) for a fieldless enum: `choices!(Enum { Variant =>
/// "name" : "help", ... })`.
#[macro_export]
macro_rules! choices {
    ($ty:ident { $($variant:ident => $name:literal : $help:literal),+ $(,)? }) => {
        impl $crate::choice::Choice for $ty {
            const ALL: &'static [Self] = &[$($ty::$variant),+];

            fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }

            fn help(self) -> &'static str {
                match self {
                    $($ty::$variant => $help),+
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str($crate::choice::Choice::name(*self))
            }
        }
    };
}

/// How descriptors are stored in shards, as a recipe chooses it (`[encoder] dtype`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DescriptorDtype {
    #[default]
    F16,
    F32,
}

impl DescriptorDtype {
    /// Bytes per stored value.
    pub fn bytes(self) -> u64 {
        match self {
            DescriptorDtype::F16 => 2,
            DescriptorDtype::F32 => 4,
        }
    }
}

/// The encoder's arithmetic, as a recipe or a command chooses it (`[encoder] precision`, `--precision`).
/// What a command asks for: `auto` takes bf16 where the CPU multiplies bf16 natively, else f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PrecisionChoice {
    F32,
    Bf16,
    #[default]
    Auto,
}

crate::choices!(PrecisionChoice {
    F32 => "f32": "f32 everywhere",
    Bf16 => "bf16": "bf16 matrix products with f32 accumulation",
    Auto => "auto": "bf16 where the CPU multiplies bf16 natively (AMX or AVX512-BF16), else f32",
});

/// The arithmetic an encoder runs, recorded in every database it builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 everywhere.
    #[default]
    F32,
    /// The backbone's and branches' matrix products in bf16 with f32 accumulation; everything else f32.
    Bf16,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        })
    }
}

/// The place index a database searches by, as a recipe (`[index] kind`) or `hevpr index build --kind`
/// chooses it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IndexKind {
    #[default]
    Exact,
    Pq,
    IvfPq,
}

crate::choices!(IndexKind {
    Exact => "exact": "every full descriptor scanned (the default)",
    Pq => "pq": "product-quantisation codes scanned, the short list re-ranked from the full descriptors",
    IvfPq => "ivf-pq": "inverted lists of product-quantisation codes: only the best lists scanned, then re-ranked",
});

/// How far simulated photos differ from the map: the presets of `hevpr synth-queries --realism`, which
/// `crate::render` turns into each change's largest value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RealismLevel {
    #[default]
    None,
    Mild,
    Hard,
}

crate::choices!(RealismLevel {
    None => "none": "photos cut from the map: nadir, its colours, JPEG quality 90",
    Mild => "mild": "tilt up to 3 degrees, a light colour cast, haze and season shift, slight blur, JPEG 75 and up",
    Hard => "hard": "tilt up to 10 degrees, strong colour cast, haze and season shift, blur and defocus, noise, JPEG 35 and up",
});

#[cfg(test)]
mod tests {
    use super::Choice;

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Side {
        Left,
        Right,
    }
    crate::choices!(Side { Left => "left": "the left one", Right => "right": "" });

    #[test]
    fn names_round_trip_and_unknown_names_are_none() {
        for &s in Side::ALL {
            assert_eq!(Side::from_name(s.name()), Some(s));
            assert_eq!(s.to_string(), s.name());
        }
        assert_eq!(Side::Left.help(), "the left one");
        assert_eq!(Side::from_name("Left"), None);
    }
}
