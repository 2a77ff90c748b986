//! The risk frontier: which models no other beats on two criteria at once.

/// For each point `(x, y)` (both to be maximised), whether no other point is at least as good on
/// both and strictly better on one. Equal points do not dominate each other. Quadratic, for the
/// tens of models a sweep makes.
pub fn non_dominated(points: &[(f64, f64)]) -> Vec<bool> {
    points
        .iter()
        .map(|&(x, y)| {
            !points
                .iter()
                .any(|&(a, b)| a >= x && b >= y && (a > x || b > y))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Worked by hand: (1, 5) and (3, 3) and (4, 1) trade off; (2, 2) is beaten by (3, 3);
    /// (4, 0) by (4, 1); the duplicate (3, 3) stays non-dominated.
    #[test]
    fn a_hand_worked_frontier() {
        let pts = [
            (1.0, 5.0),
            (2.0, 2.0),
            (3.0, 3.0),
            (4.0, 1.0),
            (4.0, 0.0),
            (3.0, 3.0),
        ];
        assert_eq!(non_dominated(&pts), [true, false, true, true, false, true]);
        assert_eq!(non_dominated(&[]), Vec::<bool>::new());
        assert_eq!(non_dominated(&[(0.0, 0.0)]), [true]);
    }
}
