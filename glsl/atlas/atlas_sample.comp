#version 460

// Bilinear RGBA samples from atlas tiles resident in a physical tile cache. The host decides which
// virtual tile (page) each sample reads and makes it resident first; the page table maps a page to
// its cache slot. Tiles carry a border of at least 2 texels, so the 2x2 footprint stays inside the
// tile even where the host's and the GPU's rounding of u*width disagree by one texel.
layout(local_size_x = 64, local_size_x_id = 0) in;
// RGBA16F tiles: two uints (four halves) per texel; otherwise one RGBA8 uint.
layout(constant_id = 1) const bool HALF = false;

struct Sample {
    vec2 uv;
    uint page;
    uint dst;
};

layout(set = 0, binding = 0) readonly buffer PageTable { uint page_table[]; };
layout(set = 0, binding = 1) readonly buffer Texels { uint texels[]; };
layout(set = 0, binding = 2) readonly buffer Samples { Sample samples[]; };
layout(set = 0, binding = 3) writeonly buffer Colors { vec4 colors[]; };

layout(push_constant) uniform Push {
    uint first;      // first sample of this group
    uint count;      // samples in this group
    uint width;      // of the sampled level
    uint height;
    uint tile;       // payload side
    uint border;
    uint pitch;      // tile + 2 * border
    uint tiles_x;    // of the sampled level
    uint first_page; // page of the level's tile (0, 0)
} pc;

vec4 fetch(uint base, int x, int y) {
    uint i = base + uint(y) * pc.pitch + uint(x);
    if (HALF) {
        return vec4(unpackHalf2x16(texels[2u * i]), unpackHalf2x16(texels[2u * i + 1u]));
    }
    return unpackUnorm4x8(texels[i]);
}

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint s = gl_GlobalInvocationID.x; s < pc.count; s += stride) {
        Sample smp = samples[pc.first + s];
        uint slot_plus_one = page_table[smp.page];
        if (slot_plus_one == 0u) {
            // Not resident: a host bug, made loud.
            colors[smp.dst] = vec4(uintBitsToFloat(0x7fc00000u));
            continue;
        }
        uint local = smp.page - pc.first_page;
        int tx = int(local % pc.tiles_x);
        int ty = int(local / pc.tiles_x);
        vec2 uv = clamp(smp.uv, vec2(0.0), vec2(1.0));
        vec2 p = uv * vec2(pc.width, pc.height) - 0.5;
        vec2 p0 = floor(p);
        vec2 f = p - p0;
        int hi = int(pc.pitch) - 2;
        int lx = clamp(int(p0.x) - tx * int(pc.tile) + int(pc.border), 0, hi);
        int ly = clamp(int(p0.y) - ty * int(pc.tile) + int(pc.border), 0, hi);
        uint base = (slot_plus_one - 1u) * pc.pitch * pc.pitch;
        vec4 c00 = fetch(base, lx, ly);
        vec4 c10 = fetch(base, lx + 1, ly);
        vec4 c01 = fetch(base, lx, ly + 1);
        vec4 c11 = fetch(base, lx + 1, ly + 1);
        colors[smp.dst] = mix(mix(c00, c10, f.x), mix(c01, c11, f.x), f.y);
    }
}
