//! The coordinator binary. Grid expansion, dispatch, the SQLite store and reports land with
//! their issues; until then it only reports its version and the protocol it speaks.

use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    name = "coordinator",
    version,
    about = "groundlab coordinator (sweeps land with the coordinator issue)"
)]
struct Cli {}

fn main() {
    let _ = Cli::parse();
    println!(
        "groundlab coordinator {} (protocol {}): `sweep` is not built yet; see the README",
        env!("CARGO_PKG_VERSION"),
        groundlab_shared::PROTOCOL_VERSION
    );
}
