//! Prints `zima dataset inspect`'s JSON report of an MCAP file:
//! `cargo run -p zima-train --example dataset_inspect -- FILE.mcap`.
fn main() {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: inspect FILE.mcap");
        std::process::exit(2);
    };
    match zima_train::data::inspect_report(std::path::Path::new(&path)) {
        Ok(v) => println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
