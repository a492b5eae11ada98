//! The real VGG-19 weights, for the command-line tests that stylize.

/// Asserts that the real VGG-19 weights are in the cache: the tests that stylize need them,
/// and CI, which runs those tests, fetches them first.
pub fn require_vgg_weights() {
    let weights = stylecity::vgg::weights::default_cache_path().unwrap();
    assert!(
        weights.is_file(),
        "this test needs the real VGG-19 weights at {} (run `stylecity weights fetch`)",
        weights.display()
    );
}
