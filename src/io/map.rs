//! [`Map`], the CPU-side single-channel float map, and its one conversion from a tensor.
use std::ops::{Deref, Index, IndexMut};

use ndarray::{Array2, ArrayViewMut2};
use tch::{Device, Kind, Tensor};

use crate::{Error, Result};

/// A single-channel float map (depth, probability, uncertainty, mask): `[H, W]`, indexed
/// `map[[y, x]]`, top row first.
///
/// It is an [`ndarray::Array2`] (read through `Deref`: `dim()`, `view()`, `rows()`,
/// `indexed_iter()`, [`ndarray::Zip`], ...) that is always in standard (row-major, contiguous)
/// layout, so [`Map::as_slice`] cannot fail and files and tensors convert with one copy. For that
/// reason it is mutated through [`Map::view_mut`], [`Map::as_slice_mut`] or `map[[y, x]] = v`,
/// not through a `&mut Array2` that could reorder its axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Map(Array2<f32>);

impl Map {
    /// A `[height, width]` map filled with `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Self {
        Map(Array2::from_elem((height, width), value))
    }

    /// A `[height, width]` map of the row-major values `data`; panics unless
    /// `data.len() == width * height`.
    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Self {
        let n = data.len();
        Map(
            Array2::from_shape_vec((height, width), data).unwrap_or_else(|_| {
                panic!(
                    "a {width}x{height} map needs {} values, got {n}",
                    width * height
                )
            }),
        )
    }

    /// The last two dimensions of a `[.., H, W]` float tensor on any device, whose leading
    /// dimensions hold a single map (e.g. `[1, 1, H, W]`); other kinds are converted to float.
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let size = t.size();
        let &[ref leading @ .., h, w] = &size[..] else {
            return Err(Error::Msg(format!(
                "a map needs a [.., H, W] tensor, not {size:?}"
            )));
        };
        if leading.iter().any(|&d| d != 1) {
            return Err(Error::Msg(format!(
                "a [.., H, W] tensor of one map, not {size:?}"
            )));
        }
        let data = Vec::<f32>::try_from(
            t.f_to_device(Device::Cpu)?
                .f_to_kind(Kind::Float)?
                .f_contiguous()?
                .f_view([-1])?,
        )?;
        Ok(Map::from_vec(w as usize, h as usize, data))
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.0.ncols()
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.0.nrows()
    }

    /// The `height * width` values, row-major: `[y * width + x]`.
    pub fn as_slice(&self) -> &[f32] {
        self.0.as_slice().expect("a Map is in standard layout")
    }

    /// [`Map::as_slice`], mutable.
    pub fn as_slice_mut(&mut self) -> &mut [f32] {
        self.0.as_slice_mut().expect("a Map is in standard layout")
    }

    /// A mutable `[H, W]` view.
    pub fn view_mut(&mut self) -> ArrayViewMut2<'_, f32> {
        self.0.view_mut()
    }

    /// The row-major values, without a copy.
    pub fn into_vec(self) -> Vec<f32> {
        let (data, offset) = self.0.into_raw_vec_and_offset();
        debug_assert!(matches!(offset, None | Some(0)));
        data
    }
}

impl From<Array2<f32>> for Map {
    /// Copies into standard layout only when `a` is not in it already.
    fn from(a: Array2<f32>) -> Self {
        if a.is_standard_layout() {
            Map(a)
        } else {
            Map(a.as_standard_layout().into_owned())
        }
    }
}

impl Deref for Map {
    type Target = Array2<f32>;

    fn deref(&self) -> &Array2<f32> {
        &self.0
    }
}

impl Index<[usize; 2]> for Map {
    type Output = f32;

    fn index(&self, yx: [usize; 2]) -> &f32 {
        &self.0[yx]
    }
}

impl IndexMut<[usize; 2]> for Map {
    fn index_mut(&mut self, yx: [usize; 2]) -> &mut f32 {
        &mut self.0[yx]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_contiguous_and_top_first() {
        let m = Map::from_vec(3, 2, vec![0., 1., 2., 10., 11., 12.]);
        assert_eq!((m.width(), m.height(), m.dim()), (3, 2, (2, 3)));
        assert_eq!(m[[1, 2]], 12.0);
        assert_eq!(m.as_slice()[3 + 2], 12.0);
        let t = Map::from(m.t().to_owned());
        assert_eq!(t.as_slice(), &[0., 10., 1., 11., 2., 12.]);
        assert_eq!(t.into_vec(), vec![0., 10., 1., 11., 2., 12.]);
    }

    #[test]
    fn from_tensor_takes_one_map_of_any_kind() {
        let t = Tensor::arange(6, (Kind::Int64, Device::Cpu)).view([1, 1, 2, 3]);
        let m = Map::from_tensor(&t).unwrap();
        assert_eq!(m, Map::from_vec(3, 2, vec![0., 1., 2., 3., 4., 5.]));
        // A transposed (non-contiguous) tensor gives its logical order.
        let m = Map::from_tensor(&t.view([2, 3]).tr()).unwrap();
        assert_eq!(m.as_slice(), &[0., 3., 1., 4., 2., 5.]);
        assert!(Map::from_tensor(&t.view([2, 1, 3])).is_err(), "two maps");
        assert!(Map::from_tensor(&t.view([6])).is_err(), "no rows");
    }
}
