//! Conjugate gradient for A x = b with A given as a product (mjrl's `cg_solve`).

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Solve A x = b from `x0` with at most `iters` iterations (stops when r.r < `tol`).
pub fn cg_solve<F>(mut apply: F, b: &[f64], x0: &[f64], iters: usize, tol: f64) -> Vec<f64>
where
    F: FnMut(&[f64]) -> Vec<f64>,
{
    let mut x = x0.to_vec();
    let ax = apply(&x);
    let mut r: Vec<f64> = b.iter().zip(&ax).map(|(b, a)| b - a).collect();
    let mut p = r.clone();
    let mut rr = dot(&r, &r);
    for _ in 0..iters {
        if rr < tol {
            break;
        }
        let ap = apply(&p);
        let pap = dot(&p, &ap);
        if pap <= 0.0 || !pap.is_finite() {
            break;
        }
        let alpha = rr / pap;
        for i in 0..x.len() {
            x[i] += alpha * p[i];
            r[i] -= alpha * ap[i];
        }
        let rr_new = dot(&r, &r);
        let beta = rr_new / rr;
        for i in 0..p.len() {
            p[i] = r[i] + beta * p[i];
        }
        rr = rr_new;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_a_spd_system() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]];
        let b = [1.0, 2.0, 3.0];
        let mul = |v: &[f64]| (0..3).map(|i| dot(&a[i], v)).collect::<Vec<_>>();
        let x = cg_solve(mul, &b, &[0.0; 3], 10, 1e-20);
        let ax = mul(&x);
        for i in 0..3 {
            assert!((ax[i] - b[i]).abs() < 1e-9);
        }
    }
}
