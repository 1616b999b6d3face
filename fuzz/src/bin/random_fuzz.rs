//! The cargo-fuzz-free fallback: feeds seeded random bytes and mutations of the valid inputs in
//! `fuzz/seeds/<target>/` to each parser for a given time and fails on the first panic, saving the
//! input to `fuzz/artifacts/<target>/`.
//!
//! `random_fuzz [seconds per target] [target...]` (default 60 s, all targets); the seed of the
//! random generator is `FUZZ_SEED` (default 0), so a run can be repeated.
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Tokens that parsers give special meaning to, spliced into inputs.
const DICTIONARY: &[&str] = &[
    "Pf",
    "PF",
    "-1",
    "1",
    "0",
    "nan",
    "inf",
    "-inf",
    "1e400",
    "18446744073709551616",
    "4294967296",
    "&",
    "\n",
    "\r\n",
    " ",
    "extrinsic",
    "intrinsic",
    "ply",
    "end_header",
    "element vertex ",
    "property float x",
    "property list uchar int i",
    "format binary_little_endian 1.0",
    "format ascii 1.0",
    "format binary_big_endian 1.0",
    ": ",
    "- ",
    "[",
    "]",
    "{",
    "}",
    "~",
    "train:\n  ",
    "&a ",
    "*a",
    "<<: ",
];

fn mutate(rng: &mut ChaCha8Rng, input: &mut Vec<u8>) {
    for _ in 0..rng.random_range(1..=8) {
        let len = input.len();
        match rng.random_range(0..7) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                input[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                input[i] = rng.random();
            }
            2 => {
                let i = rng.random_range(0..=len);
                let word = DICTIONARY[rng.random_range(0..DICTIONARY.len())];
                input.splice(i..i, word.bytes());
            }
            3 if len > 0 => {
                let a = rng.random_range(0..len);
                let b = rng.random_range(a..=len.min(a + 16));
                input.drain(a..b);
            }
            4 if len > 0 => input.truncate(rng.random_range(0..len)),
            5 if len > 0 => {
                let a = rng.random_range(0..len);
                let b = rng.random_range(a..=len.min(a + 64));
                let chunk = input[a..b].to_vec();
                let i = rng.random_range(0..=len);
                input.splice(i..i, chunk);
            }
            _ => {
                let i = rng.random_range(0..=len);
                let n = rng.random_range(0..8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                input.splice(i..i, bytes);
            }
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seconds: u64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(60);
    let wanted: Vec<&str> = args.iter().skip(1).map(String::as_str).collect();
    let seed: u64 = std::env::var("FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // Panics are caught and reported below; the default hook would print each one.
    std::panic::set_hook(Box::new(|_| {}));
    let mut failed = false;
    for (name, target) in vismvsnet_fuzz::TARGETS {
        if !wanted.is_empty() && !wanted.contains(&name) {
            continue;
        }
        let seeds: Vec<Vec<u8>> = std::fs::read_dir(root.join("seeds").join(name))
            .map(|d| {
                d.filter_map(|e| std::fs::read(e.ok()?.path()).ok())
                    .collect()
            })
            .unwrap_or_default();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let start = Instant::now();
        let mut runs = 0u64;
        let mut crashed = false;
        while start.elapsed() < Duration::from_secs(seconds) {
            let mut input = if seeds.is_empty() || rng.random_bool(0.1) {
                let n = rng.random_range(0..256);
                (0..n).map(|_| rng.random()).collect()
            } else {
                seeds[rng.random_range(0..seeds.len())].clone()
            };
            mutate(&mut rng, &mut input);
            runs += 1;
            if catch_unwind(AssertUnwindSafe(|| target(&input))).is_err() {
                let dir = root.join("artifacts").join(name);
                let _ = std::fs::create_dir_all(&dir);
                let file = dir.join(format!("crash-{runs}"));
                let _ = std::fs::write(&file, &input);
                println!(
                    "{name}: PANIC after {runs} inputs; input saved to {}",
                    file.display()
                );
                crashed = true;
                break;
            }
        }
        failed |= crashed;
        if !crashed {
            println!("{name}: ok, {runs} inputs in {seconds} s, no panic");
        }
    }
    if failed {
        std::process::exit(1);
    }
}
