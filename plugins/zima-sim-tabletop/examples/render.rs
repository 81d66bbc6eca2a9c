//! Writes PNGs of the three views for a task and seed, and times rendering.
//!
//! `cargo run --release -p zima-sim-tabletop --example render -- [task-name] [seed] [out-dir] [steps]`
//! (defaults: `pick_place/red_cube/box`, 0, `target/tabletop-views`, 0 expert steps before the
//! snapshot).

use std::io::Write;
use zima_sim_tabletop::{tasks, Expert, SimConfig, TabletopSim};

/// A minimal PNG encoder: RGB8, one IDAT with stored (uncompressed) deflate blocks.
fn png(width: usize, height: usize, rgb: &[u8]) -> Vec<u8> {
    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
    }
    let mut raw = Vec::with_capacity(height * (1 + 3 * width));
    for y in 0..height {
        raw.push(0);
        raw.extend_from_slice(&rgb[y * width * 3..(y + 1) * width * 3]);
    }
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = raw.chunks(65535).collect();
    for (i, b) in blocks.iter().enumerate() {
        z.push(u8::from(i + 1 == blocks.len()));
        z.extend_from_slice(&(b.len() as u16).to_le_bytes());
        z.extend_from_slice(&(!(b.len() as u16)).to_le_bytes());
        z.extend_from_slice(b);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + x as u32) % 65521;
        b = (b + a) % 65521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&(width as u32).to_be_bytes());
    ihdr.extend_from_slice(&(height as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map(String::as_str).unwrap_or("pick_place/red_cube/box");
    let seed: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let dir = std::path::PathBuf::from(args.get(3).map(String::as_str).unwrap_or("target/tabletop-views"));
    let steps: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let size: usize = std::env::var("SIZE").ok().map(|s| s.parse()).transpose()?.unwrap_or(64);
    let task = tasks::by_name(name)?;
    let mut sim = TabletopSim::new(SimConfig { width: size, height: size, ..SimConfig::default() })?;
    sim.reset(&task, seed);
    let mut expert = Expert::new();
    for _ in 0..steps {
        let a = expert.act(&sim)?;
        sim.step(&a)?;
    }
    std::fs::create_dir_all(&dir)?;
    let obs = sim.observe()?;
    for v in &obs.views {
        let path = dir.join(format!("{}_{}.png", name.replace('/', "_"), v.name));
        std::fs::File::create(&path)?.write_all(&png(v.image.width, v.image.height, &v.image.data))?;
        println!("wrote {}", path.display());
    }
    let n = 200;
    let t = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(sim.render_views()?);
    }
    let dt = t.elapsed().as_secs_f64() / n as f64;
    println!(
        "'{}': render 3 views {size}x{size}: {:.3} ms per observation ({} triangles)",
        obs.instruction,
        dt * 1e3,
        sim.scene_mesh()?.tris.len()
    );
    Ok(())
}
