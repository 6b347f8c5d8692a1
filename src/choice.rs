//! Choices a user names: the library's enums that a command line, a query string or a recipe picks by
//! name. Each lists its names and a line of help here, so a front end builds its parser from them
//! without the library depending on that front end.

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
