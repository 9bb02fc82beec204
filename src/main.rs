//! `fusemapd`: the fusemap daemon's command line.

fn main() {
    println!("fusemapd {}", env!("CARGO_PKG_VERSION"));
}
