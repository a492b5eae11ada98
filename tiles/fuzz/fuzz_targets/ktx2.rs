//! KTX2 (KHR_texture_basisu): header, descriptor, BasisLZ global data and level checks, then
//! Basis Universal's transcoder on whatever passes them.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = stylecity_tiles::ktx2::dimensions(data, "f.ktx2");
    let _ = stylecity_tiles::ktx2::decode(data, "f.ktx2");
});
