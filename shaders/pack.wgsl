// Packs observations [E, 4, H, W] f32 into storage form (owner: src/sim/pack.rs):
// RGB as u8 [E, 3, H, W] (4 per u32 word, little-endian) and depth as u16 [E, H, W]
// (2 per word). Quantisation: floor(clamp(v, 0, 1) * max + 0.5), identical in Rust.
// One invocation per output word; the tail word is zero-padded.

struct PackParams {   // 16 bytes
    envs: u32,
    hw: u32,
    rgb_words: u32,
    depth_words: u32,
}

@group(0) @binding(0) var<uniform> Q: PackParams;
@group(0) @binding(1) var<storage, read> obs: array<f32>;
@group(0) @binding(2) var<storage, read_write> rgb: array<u32>;
@group(0) @binding(3) var<storage, read_write> depth: array<u32>;

fn q8(v: f32) -> u32 {
    return u32(floor(clamp(v, 0.0, 1.0) * 255.0 + 0.5));
}

fn q16(v: f32) -> u32 {
    return u32(floor(clamp(v, 0.0, 1.0) * 65535.0 + 0.5));
}

@compute @workgroup_size(64)
fn pack_rgb(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = gid.x + gid.y * 65535u * 64u;
    if (w >= Q.rgb_words) {
        return;
    }
    let total = Q.envs * 3u * Q.hw;
    var word = 0u;
    for (var k = 0u; k < 4u; k = k + 1u) {
        let i = w * 4u + k;
        if (i < total) {
            let env = i / (3u * Q.hw);
            let rem = i % (3u * Q.hw);
            word = word | (q8(obs[env * 4u * Q.hw + rem]) << (8u * k));
        }
    }
    rgb[w] = word;
}

@compute @workgroup_size(64)
fn pack_depth(@builtin(global_invocation_id) gid: vec3<u32>) {
    let w = gid.x + gid.y * 65535u * 64u;
    if (w >= Q.depth_words) {
        return;
    }
    let total = Q.envs * Q.hw;
    var word = 0u;
    for (var k = 0u; k < 2u; k = k + 1u) {
        let i = w * 2u + k;
        if (i < total) {
            let env = i / Q.hw;
            let p = i % Q.hw;
            word = word | (q16(obs[env * 4u * Q.hw + 3u * Q.hw + p]) << (16u * k));
        }
    }
    depth[w] = word;
}
