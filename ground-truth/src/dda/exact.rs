//! Arithmetic without rounding where a walk's answer depends on it: which cell a point lies in,
//! and where a ray from far away enters the grid.
//!
//! Two tools, both from error-free transformations (the sum and the product of two doubles are
//! a double plus its exact rounding error, `two_sum` and `two_prod`):
//! - [`Dd`], a double-double (≈106 bits), for the entry of a ray whose origin is far from the
//!   grid: the entry point `o + s·d` keeps the digits that f64 would lose to the distance.
//! - [`exact_sign`], the exact sign of a sum of products of doubles and integers, for deciding
//!   on which side of the voxel plane `lo + k·(hi − lo)/n` a coordinate lies: every term is
//!   split into exact parts and summed as an expansion (Shewchuk), whose largest component has
//!   the sum's sign.

/// `a + b` as the rounded sum and its exact error.
#[inline(always)]
pub(super) fn two_sum(a: f64, b: f64) -> (f64, f64) {
    let s = a + b;
    let bb = s - a;
    let e = (a - (s - bb)) + (b - bb);
    (s, e)
}

/// `a · b` as the rounded product and its exact error (exact while the product neither
/// overflows nor underflows below the subnormals).
#[inline(always)]
pub(super) fn two_prod(a: f64, b: f64) -> (f64, f64) {
    let p = a * b;
    (p, a.mul_add(b, -p))
}

/// A double-double: the unevaluated sum `hi + lo` with `|lo| ≤ ulp(hi)/2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Dd {
    pub(super) hi: f64,
    pub(super) lo: f64,
}

impl Dd {
    pub(super) const ZERO: Dd = Dd { hi: 0.0, lo: 0.0 };

    pub(super) fn from(v: f64) -> Dd {
        Dd { hi: v, lo: 0.0 }
    }

    fn renormalised(hi: f64, lo: f64) -> Dd {
        let (hi, lo) = two_sum(hi, lo);
        Dd { hi, lo }
    }

    /// `a · b` of two doubles, exactly (while it neither overflows nor underflows).
    pub(super) fn prod(a: f64, b: f64) -> Dd {
        let (hi, lo) = two_prod(a, b);
        Dd { hi, lo }
    }

    /// `a − b` of two doubles, exactly.
    pub(super) fn diff(a: f64, b: f64) -> Dd {
        let (hi, lo) = two_sum(a, -b);
        Dd { hi, lo }
    }

    pub(super) fn add(self, other: Dd) -> Dd {
        let (s, e) = two_sum(self.hi, other.hi);
        Dd::renormalised(s, e + self.lo + other.lo)
    }

    pub(super) fn sub(self, other: Dd) -> Dd {
        self.add(Dd {
            hi: -other.hi,
            lo: -other.lo,
        })
    }

    /// `self · v`.
    pub(super) fn mul(self, v: f64) -> Dd {
        let (p, e) = two_prod(self.hi, v);
        Dd::renormalised(p, e + self.lo * v)
    }

    /// `self / v` (`v ≠ 0`): one correction step of the quotient.
    pub(super) fn div(self, v: f64) -> Dd {
        let q = self.hi / v;
        if !q.is_finite() {
            return Dd::from(q);
        }
        let (p, e) = two_prod(q, v);
        let r = ((self.hi - p) - e + self.lo) / v;
        Dd::renormalised(q, r)
    }

    /// Whether `self < other`.
    pub(super) fn lt(self, other: Dd) -> bool {
        self.hi < other.hi || (self.hi == other.hi && self.lo < other.lo)
    }

    /// The nearest double.
    pub(super) fn value(self) -> f64 {
        self.hi + self.lo
    }
}

/// The exact sign (−1, 0 or 1) of `Σ factors[i] · integers[i]`, or `None` when a product or
/// the sum leaves the finite doubles (then no exact answer is given).
///
/// Each product is split exactly by [`two_prod`] (the integers are below 2⁵³, so exact as
/// doubles), and the parts are accumulated into a nonoverlapping expansion ordered by magnitude
/// (Shewchuk's grow-expansion): the sign of its largest nonzero component is the sign of the sum.
pub(super) fn exact_sign(factors: &[f64], integers: &[i64]) -> Option<i32> {
    debug_assert_eq!(factors.len(), integers.len());
    let mut expansion = [0.0f64; 16];
    let mut len = 0;
    let grow = |value: f64, expansion: &mut [f64; 16], len: &mut usize| {
        let mut q = value;
        let mut out = 0;
        for i in 0..*len {
            let (s, e) = two_sum(q, expansion[i]);
            if e != 0.0 {
                expansion[out] = e;
                out += 1;
            }
            q = s;
        }
        if q != 0.0 {
            expansion[out] = q;
            out += 1;
        }
        *len = out;
    };
    for (&f, &k) in factors.iter().zip(integers) {
        let (p, e) = two_prod(f, k as f64);
        if !p.is_finite() || !e.is_finite() {
            return None;
        }
        grow(p, &mut expansion, &mut len);
        grow(e, &mut expansion, &mut len);
        if len > 14 {
            return None;
        }
    }
    if expansion[..len].iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(match len {
        0 => 0,
        _ => expansion[len - 1].signum() as i32,
    })
}

/// The cell (0 ..= n − 1) of the axis `[lo, hi]` cut into `n` equal cells that holds the
/// coordinate `lo + x` (`x` a double-double, relative to `lo`), decided exactly against the
/// planes `lo + k·(hi − lo)/n`; a point exactly on a plane belongs to the cell above it when
/// `towards_lower` is false and to the one below when it is true (the cell a ray moving down the
/// axis enters). Points outside the axis give the nearest end cell.
pub(super) fn exact_cell(x: Dd, lo: f64, hi: f64, n: i64, towards_lower: bool) -> i64 {
    // Side of lo + x against plane k: sign(n·x − k·(hi − lo)), all terms exact.
    let side = |k: i64| exact_sign(&[x.hi, x.lo, lo, hi], &[n, n, k, -k]);
    let estimate = (x.hi / (hi - lo) * n as f64).floor();
    let mut k = if estimate.is_finite() {
        (estimate.max(0.0).min((n - 1) as f64)) as i64
    } else {
        0
    };
    // Without an exact answer (coordinates near f64's range) the estimate stands.
    let Some(_) = side(k) else { return k };
    // Move down while x lies below plane k (or on it, moving down), up while on or above k + 1.
    let below = |k: i64| match side(k) {
        Some(s) => s < 0 || (s == 0 && towards_lower),
        None => false,
    };
    while k > 0 && below(k) {
        k -= 1;
    }
    while k < n - 1 && !below(k + 1) {
        k += 1;
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_sum_and_two_prod_are_exact() {
        let (s, e) = two_sum(1.0, 1e-20);
        assert_eq!((s, e), (1.0, 1e-20));
        let a = 1.0 + f64::EPSILON;
        let (p, e) = two_prod(a, a);
        // (1 + ε)² = 1 + 2ε + ε²: the product rounds ε² away, the error keeps it.
        assert_eq!(p, 1.0 + 2.0 * f64::EPSILON);
        assert_eq!(e, f64::EPSILON * f64::EPSILON);
    }

    #[test]
    fn double_double_keeps_digits_that_f64_loses() {
        // (1e17 + 3) − 1e17 is 0 or 4 in f64, 3 here.
        let big = Dd::from(1e17).add(Dd::from(3.0));
        assert_eq!(big.sub(Dd::from(1e17)).value(), 3.0);
        // 1/3 · 3 = 1 to ~1e-32.
        let third = Dd::from(1.0).div(3.0);
        let one = third.mul(3.0).sub(Dd::from(1.0));
        assert!(one.value().abs() < 1e-31, "{one:?}");
        assert!(Dd::diff(1.0, 1e-30).lt(Dd::from(1.0)));
    }

    #[test]
    fn exact_sign_sees_differences_below_the_rounding() {
        // 3·(1/3 rounded) − 1 is −5.55e-17, nonzero although 3·x rounds to 1.
        let x = 1.0 / 3.0;
        assert_eq!(exact_sign(&[x, 1.0], &[3, -1]), Some(-1));
        assert_eq!(exact_sign(&[0.5, 1.0], &[2, -1]), Some(0));
        assert_eq!(exact_sign(&[1e300, 1e300], &[1 << 40, 1]), None);
    }

    #[test]
    fn exact_cell_decides_on_the_plane_itself() {
        // The reproducer: f32 bounds −0.3 .. 0.7 in 7 cells, a coordinate 4.8e-17 below the
        // plane of cell 6, which rounding puts in cell 6.
        let (lo, hi) = (-0.3f32 as f64, 0.7f32 as f64);
        let x = 0.557_142_845_221_928_1;
        assert_eq!(exact_cell(Dd::diff(x, lo), lo, hi, 7, false), 5);
        assert_eq!(exact_cell(Dd::diff(x.next_up(), lo), lo, hi, 7, false), 6);
        // Exactly on a plane: the cell above, or below moving down.
        assert_eq!(exact_cell(Dd::from(0.5), 0.0, 1.0, 4, false), 2);
        assert_eq!(exact_cell(Dd::from(0.5), 0.0, 1.0, 4, true), 1);
        // Ends and outside.
        assert_eq!(exact_cell(Dd::from(0.0), 0.0, 1.0, 4, true), 0);
        assert_eq!(exact_cell(Dd::from(1.0), 0.0, 1.0, 4, false), 3);
        assert_eq!(exact_cell(Dd::from(-5.0), 0.0, 1.0, 4, false), 0);
        assert_eq!(exact_cell(Dd::from(7.0), 0.0, 1.0, 4, false), 3);
        // The low part counts: 0.25 − 1e-30 lies in cell 0.
        let x = Dd {
            hi: 0.25,
            lo: -1e-30,
        };
        assert_eq!(exact_cell(x, 0.0, 1.0, 4, false), 0);
        // Relative to a far lower corner.
        let x = Dd::diff(1e7 + 0.25, 1e7);
        assert_eq!(exact_cell(x, 1e7, 1e7 + 1.0, 4, false), 1);
        assert_eq!(exact_cell(x, 1e7, 1e7 + 1.0, 4, true), 0);
    }
}
