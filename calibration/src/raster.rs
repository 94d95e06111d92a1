//! Small raster helpers shared by the detectors: smoothed I_delta and connected components.

/// 3x3 mean of I_delta = reference - image, grey levels (edges use the available neighbours).
pub(crate) fn smoothed_delta(
    reference: &[u8],
    image: &[u8],
    width: usize,
    height: usize,
) -> Vec<f32> {
    let delta: Vec<f32> = reference
        .iter()
        .zip(image)
        .map(|(r, c)| f32::from(*r) - f32::from(*c))
        .collect();
    let mut out = vec![0.0; delta.len()];
    for v in 0..height {
        for u in 0..width {
            let (mut sum, mut count) = (0.0, 0.0);
            for nv in v.saturating_sub(1)..(v + 2).min(height) {
                for nu in u.saturating_sub(1)..(u + 2).min(width) {
                    sum += delta[nv * width + nu];
                    count += 1.0;
                }
            }
            out[v * width + u] = sum / count;
        }
    }
    out
}

/// 8-connected flood fill of `mask` from `seed`, marking `labels` with `label`; returns the
/// pixels of the component (empty when the seed is outside the mask or already labelled).
pub(crate) fn flood_fill(
    mask: &[bool],
    labels: &mut [u32],
    width: usize,
    height: usize,
    seed: usize,
    label: u32,
) -> Vec<usize> {
    let mut pixels = Vec::new();
    if !mask[seed] || labels[seed] != 0 {
        return pixels;
    }
    labels[seed] = label;
    let mut stack = vec![seed];
    while let Some(i) = stack.pop() {
        pixels.push(i);
        let (u, v) = ((i % width) as isize, (i / width) as isize);
        for dv in -1..=1 {
            for du in -1..=1 {
                let (nu, nv) = (u + du, v + dv);
                if nu < 0 || nv < 0 || nu >= width as isize || nv >= height as isize {
                    continue;
                }
                let j = nv as usize * width + nu as usize;
                if mask[j] && labels[j] == 0 {
                    labels[j] = label;
                    stack.push(j);
                }
            }
        }
    }
    pixels
}

/// All 8-connected components of `mask`, each as its pixel list.
pub(crate) fn components(mask: &[bool], width: usize, height: usize) -> Vec<Vec<usize>> {
    let mut labels = vec![0u32; mask.len()];
    let mut found = Vec::new();
    for seed in 0..mask.len() {
        if mask[seed] && labels[seed] == 0 {
            let label = found.len() as u32 + 1;
            found.push(flood_fill(mask, &mut labels, width, height, seed, label));
        }
    }
    found
}
