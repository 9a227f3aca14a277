//! AFL target: `driftless::server::fuzz::snapshot`.

fn main() {
    afl::fuzz!(|data: &[u8]| {
        driftless::server::fuzz::snapshot(data);
    });
}
