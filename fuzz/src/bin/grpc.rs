//! AFL target: `driftless::server::fuzz::grpc`.

fn main() {
    afl::fuzz!(|data: &[u8]| {
        driftless::server::fuzz::grpc(data);
    });
}
