//! The hevpr-sql binary itself (the full `hevpr sql` checks are in hevpr's tests/it/sql.rs, which runs it
//! through `hevpr sql`): what it is given that is not a database or a tile set, and bad arguments, are
//! one line naming the problem, exit 2.

use std::process::Command;

fn run(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_hevpr-sql"))
        .args(args)
        .output()
        .unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_folder_that_is_no_database_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().to_str().unwrap();
    let (code, e) = run(&[path, "SELECT 1"]);
    assert_eq!(code, Some(2), "{e}");
    assert!(
        e.starts_with("hevpr: ") && e.contains(path) && e.contains("is neither a database"),
        "{e}"
    );
    assert_eq!(e.lines().count(), 1, "{e}");
}

#[test]
fn bad_arguments_are_one_line() {
    let (code, e) = run(&["--table", "nameonly", "db", "SELECT 1"]);
    assert_eq!(code, Some(2), "{e}");
    assert!(
        e.starts_with("hevpr: ") && e.contains("NAME=PATH") && e.lines().count() == 1,
        "{e}"
    );
    let (code, e) = run(&[]);
    assert_eq!(code, Some(2), "{e}");
    assert!(e.contains("required"), "{e}");
}
