// Multi-resolution 2D hash grid (Müller et al. 2022), one per region. The including shader
// declares the spec constants LEVELS and FEATURES and the buffers `levels` (uvec4 per level:
// its cells along u and v, 16 bits each, u low; entry offset from the start of `params`; entry
// count; dense flag; LEVELS per
// region, region after region, since each region's grid is sized from its own texture) and
// `params` (the flat parameter buffer).
#ifndef HASH_GRID_GLSL
#define HASH_GRID_GLSL

// Entry index and bilinear weight of each of the 4 vertices around `uv` at level `l` of the
// levels table (region * LEVELS + level).
// A level of rx×ry cells tiles the unit square with them and has a vertex at each cell's
// centre, vertex (i, j) at ((i + 0.5) / rx, (j + 0.5) / ry). At the finest level, one cell per
// texel along each axis, the vertices are the texel centres, where the
// bilinear lookup distillation learns has its nodes, so that level alone is that lookup;
// vertices on the texel corners made it bilinear between the texel edges instead, which no
// choice of theirs fits inside every texel (README, "How big the field is"). Beyond the outer
// vertices the level is constant, as a clamp-to-edge lookup.
// Dense levels index the rx·ry vertices directly; larger ones use the spatial hash
// x*1 xor y*2654435761 modulo the (power-of-two) table size.
void grid_corners(uint l, vec2 uv, out uint entry[4], out float weight[4]) {
    uvec4 lv = levels[l];
    uint rx = lv.x & 0xffffu;
    vec2 res = vec2(float(rx), float(lv.x >> 16u));
    vec2 pos = clamp(clamp(uv, 0.0, 1.0) * res - 0.5, vec2(0.0), res - 1.0);
    vec2 cell = min(floor(pos), res - 2.0);
    vec2 f = pos - cell;
    uvec2 c = uvec2(cell);
    for (uint k = 0u; k < 4u; ++k) {
        uvec2 p = c + uvec2(k & 1u, k >> 1u);
        uint e = lv.w != 0u ? p.y * rx + p.x : (p.x ^ (p.y * 2654435761u)) & (lv.z - 1u);
        entry[k] = lv.y + e;
        float wx = (k & 1u) != 0u ? f.x : 1.0 - f.x;
        float wy = (k >> 1u) != 0u ? f.y : 1.0 - f.y;
        weight[k] = wx * wy;
    }
}

#endif
