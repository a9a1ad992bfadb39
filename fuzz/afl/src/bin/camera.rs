fn main() {
    afl::fuzz!(|data: &[u8]| rig_fuzz_afl::camera(data));
}
