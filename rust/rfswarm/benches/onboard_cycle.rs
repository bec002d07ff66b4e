//! Runs N on-board control cycles and N observer scans (at the capacity limits: 12 in-neighbours;
//! 100 components, 50 measurements), for instruction counts under callgrind:
//!
//!     cargo bench -p rfswarm --bench onboard_cycle --no-run   # prints the executable
//!     valgrind --tool=callgrind <executable> control 0
//!     valgrind --tool=callgrind <executable> control 1000
//!
//! The difference of the two totals divided by 1000 is the count per call (set-up cancels).
//! Modes: `control`, `scan` (separated agents), `scan-dense` (one cluster, work set 400).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use rfswarm::testing::onboard as setup;

fn main() {
    // (cargo bench passes `--bench`; only the positional arguments count)
    let args: Vec<String> = std::env::args().filter(|a| !a.starts_with("--")).collect();
    let mode = args.get(1).map(String::as_str).unwrap_or("control");
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let mut acc = 0.0;
    match mode {
        "control" => {
            let (c, st, av) = setup::controller();
            let own = [0.1, 0.2, -0.1, 0.0, 1e-3, 0.0];
            for k in 0..n {
                acc += c.control(k % 240, &own, &st, &av).unwrap()[0];
            }
        }
        "scan" | "scan-dense" => {
            let dense = mode == "scan-dense";
            let (mut f, z, [w, m, p]) = setup::observer(dense, if dense { 400 } else { 5151 });
            for _ in 0..n {
                f.set_intensity(&w, &m, &p).unwrap(); // the same prior every scan
                acc += f.step(&z).unwrap().components as f64;
            }
        }
        _ => panic!("mode: control | scan | scan-dense"),
    }
    println!("{mode} x {n}: checksum {acc:.6e}");
}
