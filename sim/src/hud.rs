//! A tiny 3x5 bitmap font and HUD drawing for `sim drive` (no font files needed).

/// Glyph rows, 3 bits each (MSB = left), for the characters the HUD uses.
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [7, 4, 4, 4, 7],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [7, 4, 5, 5, 7],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 7],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [7, 5, 5, 5, 7],
        'P' => [7, 5, 7, 4, 4],
        'Q' => [7, 5, 5, 7, 1],
        'R' => [6, 5, 6, 5, 5],
        'S' => [7, 4, 7, 1, 7],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        ':' => [0, 2, 0, 2, 0],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '%' => [5, 1, 2, 4, 5],
        '=' => [0, 7, 0, 7, 0],
        _ => [0; 5],
    }
}

#[allow(clippy::too_many_arguments)]
/// Draws `text` into a 0RGB u32 frame at (x, y) with pixel size `scale`.
pub fn text(
    buf: &mut [u32],
    w: usize,
    h: usize,
    x: usize,
    y: usize,
    scale: usize,
    colour: u32,
    text: &str,
) {
    let mut cx = x;
    for c in text.chars() {
        let g = glyph(c);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    fill(
                        buf,
                        w,
                        h,
                        cx + col * scale,
                        y + row * scale,
                        scale,
                        scale,
                        colour,
                    );
                }
            }
        }
        cx += 4 * scale;
    }
}

#[allow(clippy::too_many_arguments)]
pub fn fill(
    buf: &mut [u32],
    w: usize,
    h: usize,
    x: usize,
    y: usize,
    fw: usize,
    fh: usize,
    colour: u32,
) {
    for yy in y..(y + fh).min(h) {
        for xx in x..(x + fw).min(w) {
            buf[yy * w + xx] = colour;
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn draws_inside_the_frame_only() {
        let (w, h) = (20, 10);
        let mut b = vec![0u32; w * h];
        super::text(&mut b, w, h, 15, 7, 2, 0xffffff, "88");
        assert!(b.iter().any(|&p| p != 0));
    }
}
