//! Plain-text point lists (`.xyz`, `.txt`): one point per line, `x y z` or `x y z nx ny nz`.
//!
//! Values are separated by whitespace and/or commas. Blank lines and comments (`#` anywhere on a
//! line, or a line starting with `//`, as CloudCompare writes its header) are skipped. Every row
//! must have the same number of columns, 3 or 6; errors name the line.

use glam::{DVec3, Vec3};

use crate::io::{dvec3, IoError};
use crate::scene::Scene;

const FORMAT: &str = "XYZ";

/// Reads an XYZ point list held in memory.
pub fn read(bytes: &[u8]) -> Result<Scene, IoError> {
    let mut positions: Vec<DVec3> = Vec::new();
    let mut normals: Vec<Vec3> = Vec::new();
    // Fixed by the first data row.
    let mut columns: Option<usize> = None;
    for (i, line) in bytes.split(|&b| b == b'\n').enumerate() {
        let Some(values) = parse_line(line, i + 1, &mut columns)? else {
            continue;
        };
        positions.push(dvec3(values[0], values[1], values[2]));
        if columns == Some(6) {
            normals.push(DVec3::new(values[3], values[4], values[5]).as_vec3());
        }
    }
    let normals = (columns == Some(6)).then_some(normals);
    Ok(Scene::from_world(positions, normals, None, Vec::new())?)
}

/// One line (number `number`, from 1) of an XYZ list: its values, or `None` for a blank or
/// comment line. The first data row fixes `columns` (3 or 6); every later row must match it.
pub(crate) fn parse_line(
    line: &[u8],
    number: usize,
    columns: &mut Option<usize>,
) -> Result<Option<[f64; 6]>, IoError> {
    let error = |message: String| IoError::malformed(FORMAT, format!("line {number}: {message}"));
    let line = match line.iter().position(|&b| b == b'#') {
        Some(hash) => &line[..hash],
        None => line,
    };
    let line = line.trim_ascii();
    if line.is_empty() || line.starts_with(b"//") {
        return Ok(None);
    }
    let mut values = [0.0f64; 6];
    let mut count = 0;
    for token in line
        .split(|&b| b == b',' || b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
    {
        if let Some(slot) = values.get_mut(count) {
            *slot = std::str::from_utf8(token)
                .ok()
                .and_then(|t| t.parse::<f64>().ok())
                .ok_or_else(|| {
                    error(format!(
                        "{:?} is not a number",
                        String::from_utf8_lossy(token)
                    ))
                })?;
        }
        count += 1;
    }
    match *columns {
        None if count == 3 || count == 6 => *columns = Some(count),
        None => {
            return Err(error(format!(
                "expected 3 columns (x y z) or 6 (x y z nx ny nz), found {count}"
            )))
        }
        Some(expected) if expected != count => {
            return Err(error(format!(
                "{count} columns, but the rows before have {expected}"
            )))
        }
        Some(_) => {}
    }
    Ok(Some(values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::SceneError;

    fn message(bytes: &[u8]) -> String {
        read(bytes).unwrap_err().to_string()
    }

    #[test]
    fn three_columns_with_comments_and_blank_lines() {
        let s =
            read(b"# a scan\n//X,Y,Z\n\n1 2 3\n  3\t2 1 # trailing comment\r\n5,6,7\n2, 2, 2\n")
                .unwrap();
        assert_eq!(s.len(), 4);
        assert_eq!(s.origin, DVec3::new(3.0, 4.0, 4.0));
        assert_eq!(s.positions[2], Vec3::new(2.0, 2.0, 3.0));
        assert!(s.normals.is_none() && s.colors.is_none() && !s.is_mesh());
    }

    #[test]
    fn six_columns_give_normals() {
        let s = read(b"0 0 0 0 0 1\n1e6 2 3 1,0,0\n").unwrap();
        assert_eq!(s.normals, Some(vec![Vec3::Z, Vec3::X]));
        assert_eq!(s.origin, DVec3::new(5e5, 1.0, 1.5));
    }

    #[test]
    fn bad_lines_name_their_number() {
        let err = message(b"1 2 3\n# fine\n4 five 6\n");
        assert!(err.contains("line 3") && err.contains("five"), "{err}");
        let err = message(b"1 2 3 4\n");
        assert!(err.contains("line 1") && err.contains("found 4"), "{err}");
        let err = message(b"1 2 3\n1 2 3 0 0 1\n");
        assert!(err.contains("line 2") && err.contains("6 columns"), "{err}");
        let err = message(b"1 2 3 0 0 1\n\n1 2 3\n");
        assert!(err.contains("line 3") && err.contains("3 columns"), "{err}");
        let err = message(b"1 2 3\n1 2 3 4 5 6 7\n");
        assert!(err.contains("line 2") && err.contains("7 columns"), "{err}");
    }

    #[test]
    fn empty_garbage_and_non_finite_input_are_errors() {
        assert!(matches!(read(b""), Err(IoError::Scene(SceneError::Empty))));
        assert!(matches!(
            read(b"# nothing\n\n"),
            Err(IoError::Scene(SceneError::Empty))
        ));
        assert!(read(&[0xff, 0xfe, 0x00, 0x12, b'\n', 0x80]).is_err());
        // NaN and inf parse, then the scene rejects them.
        assert!(matches!(
            read(b"1 2 3\nnan 0 0\n"),
            Err(IoError::Scene(SceneError::NonFinitePosition {
                index: 1,
                ..
            }))
        ));
        assert!(read(b"inf 0 0\n").is_err());
    }
}
