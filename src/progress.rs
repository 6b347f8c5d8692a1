//! Progress bars: one style for every long job (tiles, builds, caches, training, evaluation), drawn on
//! stderr only when asked for.

use indicatif::{ProgressBar, ProgressStyle};

/// The style of every bar: what it counts, the bar, the count, the rate, the time left, a message.
pub fn style(what: &str) -> ProgressStyle {
    let template =
        format!("{{spinner}} {what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}}] {{per_sec}} ETA {{eta}} {{msg}}");
    ProgressStyle::with_template(&template).expect("the template is valid")
}

/// A bar of `len` steps counting `what`, or a hidden one when `show` is false.
pub fn bar(show: bool, len: u64, what: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    b.set_style(style(what));
    b
}
