//! Fresnel integrals `C(x) = ∫₀ˣ cos(π t²/2) dt`, `S(x) = ∫₀ˣ sin(π t²/2) dt` (the
//! normalisation of `scipy.special.fresnel`), in double precision.
//!
//! - `|x| <= 1.5`: the power series, summed until the next term is below 1e-16 of the sum.
//! - `1.5 < |x| < 6`: the continued fraction of the complementary error function
//!   (modified Lentz), as in Numerical Recipes §6.9.
//! - `|x| >= 6`: the asymptotic expansion of the auxiliary functions f and g
//!   (Abramowitz & Stegun 7.3.9–7.3.10, 7.3.27–7.3.28), truncated at its smallest term,
//!   which at `x = 6` is below 1e-16.
//!
//! Odd in x; `C(±∞) = S(±∞) = ±1/2`; NaN in, NaN out.

use std::f64::consts::{FRAC_PI_2, PI};

const SERIES_MAX: f64 = 1.5;
const ASYMPTOTIC_MIN: f64 = 6.0;
const EPS: f64 = 1e-16;
const MAX_ITER: usize = 200;

/// `(C(x), S(x))`.
pub fn fresnel(x: f64) -> (f64, f64) {
    if x.is_nan() {
        return (f64::NAN, f64::NAN);
    }
    let ax = x.abs();
    let (c, s) = if ax.is_infinite() {
        (0.5, 0.5)
    } else if ax <= SERIES_MAX {
        series(ax)
    } else if ax < ASYMPTOTIC_MIN {
        continued_fraction(ax)
    } else {
        asymptotic(ax)
    };
    if x < 0.0 { (-c, -s) } else { (c, s) }
}

/// C = Σ_k (-1)^k (π/2)^{2k} x^{4k+1} / ((2k)! (4k+1)),
/// S = Σ_k (-1)^k (π/2)^{2k+1} x^{4k+3} / ((2k+1)! (4k+3)).
/// `term_n = x (π x²/2)^n / n!` feeds C for even n and S for odd n.
fn series(x: f64) -> (f64, f64) {
    let fact = FRAC_PI_2 * x * x;
    let mut term = x;
    let mut c = x;
    let mut s = 0.0;
    for n in 1..MAX_ITER {
        term *= fact / n as f64;
        // Sign: + for n mod 4 in {0, 1}, - for {2, 3}.
        let sign = if (n / 2) % 2 == 0 { 1.0 } else { -1.0 };
        let contrib = sign * term / (2 * n + 1) as f64;
        if n % 2 == 0 {
            c += contrib;
        } else {
            s += contrib;
        }
        if term < EPS * c.abs().max(s.abs()).max(f64::MIN_POSITIVE) {
            break;
        }
    }
    (c, s)
}

#[derive(Clone, Copy)]
struct Complex {
    re: f64,
    im: f64,
}

impl Complex {
    fn mul(self, o: Complex) -> Complex {
        Complex {
            re: self.re * o.re - self.im * o.im,
            im: self.re * o.im + self.im * o.re,
        }
    }
    fn inv(self) -> Complex {
        let d = self.re * self.re + self.im * self.im;
        Complex {
            re: self.re / d,
            im: -self.im / d,
        }
    }
    fn scale(self, k: f64) -> Complex {
        Complex {
            re: self.re * k,
            im: self.im * k,
        }
    }
    fn add(self, o: Complex) -> Complex {
        Complex {
            re: self.re + o.re,
            im: self.im + o.im,
        }
    }
}

/// `C + iS = (1+i)/2 · erf(√π (1-i) x / 2)`, with erfc from its continued fraction.
fn continued_fraction(x: f64) -> (f64, f64) {
    const TINY: f64 = 1e-300;
    let pix2 = PI * x * x;
    let mut b = Complex { re: 1.0, im: -pix2 };
    let mut cc = Complex {
        re: 1.0 / TINY,
        im: 0.0,
    };
    let mut d = b.inv();
    let mut h = d;
    let mut n = -1.0f64;
    for _ in 2..MAX_ITER {
        n += 2.0;
        let a = -n * (n + 1.0);
        b.re += 4.0;
        d = d.scale(a).add(b).inv();
        cc = b.add(cc.inv().scale(a));
        let del = cc.mul(d);
        h = h.mul(del);
        if (del.re - 1.0).abs() + del.im.abs() < EPS {
            break;
        }
    }
    h = h.mul(Complex { re: x, im: -x });
    let (sn, cs) = (0.5 * pix2).sin_cos();
    let e = Complex { re: cs, im: sn }.mul(h);
    let one_minus = Complex {
        re: 1.0 - e.re,
        im: -e.im,
    };
    let r = Complex { re: 0.5, im: 0.5 }.mul(one_minus);
    (r.re, r.im)
}

/// `C = 1/2 + f sin(πx²/2) - g cos(πx²/2)`, `S = 1/2 - f cos(πx²/2) - g sin(πx²/2)` with
/// `f ~ 1/(πx) Σ (-1)^m (4m-1)!! / (πx²)^{2m}`, `g ~ 1/(π² x³) Σ (-1)^m (4m+1)!! / (πx²)^{2m}`.
fn asymptotic(x: f64) -> (f64, f64) {
    let z = PI * x * x;
    let inv_z2 = 1.0 / (z * z);
    // f: terms t_m = (-1)^m (1·3·…·(4m-1)) / z^{2m}; g: u_m = (-1)^m (1·3·…·(4m+1)) / z^{2m}.
    let mut f_sum = 1.0;
    let mut g_sum = 1.0;
    let mut t = 1.0f64;
    let mut u = 1.0f64;
    for m in 1..30 {
        let k = (4 * m) as f64;
        let t_next = -t * (k - 3.0) * (k - 1.0) * inv_z2;
        let u_next = -u * (k - 1.0) * (k + 1.0) * inv_z2;
        // Stop at the smallest term of the (divergent) series.
        if t_next.abs() >= t.abs() || u_next.abs() >= u.abs() {
            break;
        }
        t = t_next;
        u = u_next;
        f_sum += t;
        g_sum += u;
        if t.abs() < EPS && u.abs() < EPS {
            break;
        }
    }
    let f = f_sum / (PI * x);
    let g = g_sum / (PI * z * x);
    let (sn, cs) = (0.5 * z).sin_cos();
    (0.5 + f * sn - g * cs, 0.5 - f * cs - g * sn)
}
