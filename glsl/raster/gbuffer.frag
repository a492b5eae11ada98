#version 450
// G-buffer fragment stage: perspective-correct UV, region, triangle and semantic ids.
// The background keeps the clear values (region = triangle = 0xffffffff).

layout(push_constant) uniform Push {
    mat4 view_proj;
    uint triangle_base;
    uint region;
} pc;

layout(location = 0) in vec2 v_uv;
layout(location = 1) flat in uint v_semantic;

layout(location = 0) out vec2 o_uv;
layout(location = 1) out uint o_region;
layout(location = 2) out uint o_triangle;
layout(location = 3) out uint o_semantic;

void main() {
    o_uv = v_uv;
    o_region = pc.region;
    // gl_PrimitiveID counts triangles from 0 within each draw.
    o_triangle = pc.triangle_base + uint(gl_PrimitiveID);
    o_semantic = v_semantic;
}
