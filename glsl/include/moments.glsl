// Running moments (count, mean, M2) and Chan et al.'s pairwise combination. Welford updates keep
// the variance of large buffers accurate in float32 where sum and sum-of-squares would cancel.
#ifndef MOMENTS_GLSL
#define MOMENTS_GLSL

vec3 moments_push(vec3 m, float x) {
    float count = m.x + 1.0;
    float delta = x - m.y;
    float mean = m.y + delta / count;
    return vec3(count, mean, m.z + delta * (x - mean));
}

vec3 moments_combine(vec3 a, vec3 b) {
    float count = a.x + b.x;
    if (count == 0.0) {
        return vec3(0.0);
    }
    float delta = b.y - a.y;
    float f = b.x / count;
    return vec3(count, a.y + delta * f, a.z + b.z + delta * delta * a.x * f);
}

#endif
