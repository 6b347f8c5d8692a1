//! The arithmetic of the encoder's matrix products: f32 (candle's own kernels) or bf16 operands with f32
//! accumulation (hevpr's AVX512-BF16 kernel or Intel MKL, see [`super::cpu::bf16`]), and the run-time choice
//! between them.

use super::cpu::{bf16, Bf16Hardware};
use super::EncoderError;
pub use crate::choice::{Precision, PrecisionChoice};

impl PrecisionChoice {
    /// The precision to run: `auto` is bf16 when the CPU has AMX or AVX512-BF16 and its kernels load
    /// (MKL for AMX), else f32 (MKL's bf16 emulation elsewhere is slower than f32). An explicit bf16 needs
    /// the kernels; the error says what was looked for.
    pub fn resolve(self) -> Result<Precision, EncoderError> {
        match self {
            PrecisionChoice::F32 => Ok(Precision::F32),
            PrecisionChoice::Bf16 => bf16::kernels()
                .map(|_| Precision::Bf16)
                .map_err(EncoderError::Precision),
            PrecisionChoice::Auto => {
                let native = Bf16Hardware::detect().native();
                Ok(if native && bf16::kernels().is_ok() {
                    Precision::Bf16
                } else {
                    Precision::F32
                })
            }
        }
    }

    /// The precision a database built with `recorded` is updated with: `auto` keeps the recorded one, so
    /// one database holds one precision; an explicit choice must equal it.
    pub fn resolve_for_update(self, recorded: Precision) -> Result<Precision, EncoderError> {
        let asked = match self {
            PrecisionChoice::Auto => PrecisionChoice::from(recorded),
            other => other,
        }
        .resolve()?;
        if asked != recorded {
            return Err(EncoderError::PrecisionMismatch { recorded, asked });
        }
        Ok(asked)
    }
}

impl From<Precision> for PrecisionChoice {
    fn from(p: Precision) -> PrecisionChoice {
        match p {
            Precision::F32 => PrecisionChoice::F32,
            Precision::Bf16 => PrecisionChoice::Bf16,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_is_always_available_and_auto_never_emulates() {
        assert_eq!(PrecisionChoice::F32.resolve().unwrap(), Precision::F32);
        let auto = PrecisionChoice::Auto.resolve().unwrap();
        if !Bf16Hardware::detect().native() {
            assert_eq!(auto, Precision::F32);
        }
    }

    #[test]
    fn an_update_keeps_the_database_precision() {
        assert_eq!(
            PrecisionChoice::Auto.resolve_for_update(Precision::F32).unwrap(),
            Precision::F32
        );
        if super::bf16::kernels().is_ok() {
            let e = PrecisionChoice::Bf16.resolve_for_update(Precision::F32).unwrap_err();
            assert!(e.to_string().contains("built with precision f32"), "{e}");
            assert_eq!(e.remedy(), Some(crate::error::Remedy::Rebuild));
        }
    }
}
