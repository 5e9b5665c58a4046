//! Links the binaries and tests against the MuJoCo that `scripts/setup` unpacks
//! into `third_party/`, with an rpath so they run without LD_LIBRARY_PATH.
use std::path::Path;

fn main() {
    let root = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
    let lib = Path::new(&root).join("third_party/mujoco/lib");
    let assets = Path::new(&root).join("third_party/gymnasium/assets");
    for needed in [lib.join("libmujoco.so"), assets.join("half_cheetah.xml")] {
        if !needed.exists() {
            panic!(
                "{} is missing: run scripts/setup first (scripts/run and scripts/test do it for you)",
                needed.display()
            );
        }
    }
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", lib.display());
    println!("cargo::rerun-if-changed={}", lib.display());
    println!("cargo::rerun-if-changed={}", assets.display());
    println!("cargo::rerun-if-changed=build.rs");
}
