use ash::vk;

use crate::common::gpu;

/// Creates a buffer of size 0 through raw Vulkan, which the spec forbids
/// (VUID-VkBufferCreateInfo-size-00912): the layer must see it, proving it is really loaded.
#[test]
fn validation_layer_reports_planted_misuse() {
    let mut ctx = gpu();
    let info = vk::BufferCreateInfo::default()
        .size(0)
        .usage(vk::BufferUsageFlags::STORAGE_BUFFER);
    // SAFETY: deliberately invalid create info; the result, if any, is destroyed at once.
    unsafe {
        if let Ok(b) = ctx.device().create_buffer(&info, None) {
            ctx.device().destroy_buffer(b, None);
        }
    }
    assert!(ctx.validation_errors() >= 1);
    let messages = ctx.validation_messages();
    assert!(
        messages
            .iter()
            .any(|m| m.contains("VUID-VkBufferCreateInfo-size-00912")),
        "{messages:#?}"
    );
    let n = ctx.validation_errors();
    ctx.expect_errors(n);
}
