//! Prints `inspect_report` JSON for a URDF (and optional mapping): the library side of
//! `zima embodiment inspect <urdf> [--mapping m.toml]`.
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let Some(urdf) = args.get(1) else {
        eprintln!("usage: inspect <robot.urdf> [mapping.toml]");
        std::process::exit(2);
    };
    let mapping = args.get(2).map(std::path::PathBuf::from);
    match zima_embodiments::inspect_report(std::path::Path::new(urdf), mapping.as_deref()) {
        Ok(v) => println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
