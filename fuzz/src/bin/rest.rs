//! AFL target: `driftless::server::fuzz::rest`.

fn main() {
    afl::fuzz!(|data: &[u8]| {
        driftless::server::fuzz::rest(data);
    });
}
