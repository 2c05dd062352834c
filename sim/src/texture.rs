//! Procedural textures: lattice value noise and its fractal sum, evaluated at surface points so
//! both cameras see the same texture on the same point (what optical flow needs).

use crate::random::mix64;

fn lattice(x: i32, y: i32, z: i32, salt: u32) -> f32 {
    let key = (x as u32 as u64)
        ^ ((y as u32 as u64) << 21)
        ^ ((z as u32 as u64) << 42)
        ^ (u64::from(salt) << 56);
    (mix64(key) >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

/// Value noise in `[0, 1]` at `p`, lattice spacing 1, trilinear with smoothstep weights.
pub fn value_noise(p: [f32; 3], salt: u32) -> f32 {
    let base = p.map(f32::floor);
    let [x, y, z] = base.map(|v| v as i32);
    let [tx, ty, tz] = [
        smooth(p[0] - base[0]),
        smooth(p[1] - base[1]),
        smooth(p[2] - base[2]),
    ];
    let plane = |dz: i32| {
        let a = lerp(
            lattice(x, y, z + dz, salt),
            lattice(x + 1, y, z + dz, salt),
            tx,
        );
        let b = lerp(
            lattice(x, y + 1, z + dz, salt),
            lattice(x + 1, y + 1, z + dz, salt),
            tx,
        );
        lerp(a, b, ty)
    };
    lerp(plane(0), plane(1), tz)
}

/// Three octaves of value noise at `p · frequency`, in `[0, 1]`.
pub fn fbm(p: [f32; 3], frequency: f32, salt: u32) -> f32 {
    let mut sum = 0.0;
    let mut amplitude = 0.5;
    let mut scale = frequency;
    for octave in 0..3 {
        sum += amplitude * value_noise(p.map(|v| v * scale), salt + octave);
        amplitude *= 0.5;
        scale *= 2.03;
    }
    sum / 0.875
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_continuous() {
        let mut previous = value_noise([0.0, 0.3, 0.7], 1);
        for i in 1..2000 {
            let x = i as f32 * 0.001;
            let v = value_noise([x, 0.3, 0.7], 1);
            assert!((0.0..=1.0).contains(&v));
            assert!((v - previous).abs() < 0.01, "jump at {x}");
            previous = v;
        }
    }

    #[test]
    fn noise_varies() {
        let values: Vec<f32> = (0..100)
            .map(|i| fbm([i as f32 * 0.37, 1.0, 2.0], 1.0, 3))
            .collect();
        let min = values.iter().cloned().fold(f32::MAX, f32::min);
        let max = values.iter().cloned().fold(f32::MIN, f32::max);
        assert!(max - min > 0.3);
    }
}
