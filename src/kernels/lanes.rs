//! The broadcast lanes of a generated subgroup body (the packed GEMM, the attention forward):
//! either one WGSL loop over lane `j` that takes lane j's values with `subgroupShuffle`, or the
//! lanes unrolled, each a constant `subgroupBroadcast`. `KernelPlan::lane_loop` picks the form
//! per driver; the statements a lane emits are the same in both, written once against `Lane`.

/// One broadcast lane as the body's statements name it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Lane {
    /// The WGSL loop variable `j`.
    Loop,
    /// Lane `j`, unrolled.
    Fixed(u32),
}

impl Lane {
    /// Lane j's value of `x`, which differs between lanes.
    pub fn take(self, x: &str) -> String {
        match self {
            Lane::Loop => format!("subgroupShuffle({x}, j)"),
            Lane::Fixed(j) => format!("subgroupBroadcast({x}, {j}u)"),
        }
    }

    /// A value's name for this lane: one name in the loop's scope, one per lane unrolled.
    pub fn name(self, base: &str) -> String {
        match self {
            Lane::Loop => base.to_string(),
            Lane::Fixed(j) => format!("{base}_l{j}"),
        }
    }

    /// The u32 expression `scale * j + offset`.
    pub fn offset(self, scale: u32, offset: u32) -> String {
        match self {
            Lane::Loop => format!("{scale}u * j + {offset}u"),
            Lane::Fixed(j) => format!("{}u", scale * j + offset),
        }
    }

    /// The indentation of a statement in the K loop's body, inside the lane loop or not.
    pub fn indent(self) -> &'static str {
        match self {
            Lane::Loop => "            ",
            Lane::Fixed(_) => "        ",
        }
    }
}

/// Writes `emit`'s statements for each of `sg` broadcast lanes: once, inside a WGSL loop over
/// `j`, with `lane_loop`; else once per lane.
pub(crate) fn for_each_lane(s: &mut String, sg: u32, lane_loop: bool, mut emit: impl FnMut(&mut String, Lane)) {
    if lane_loop {
        s.push_str("        for (var j = 0u; j < SG; j = j + 1u) {\n");
        emit(s, Lane::Loop);
        s.push_str("        }\n");
    } else {
        for j in 0..sg {
            emit(s, Lane::Fixed(j));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_forms_name_the_same_lane() {
        let mut looped = String::new();
        for_each_lane(&mut looped, 4, true, |s, l| {
            s.push_str(&format!("{}{} = {};\n", l.indent(), l.name("x"), l.take("a")))
        });
        assert_eq!(
            looped,
            "        for (var j = 0u; j < SG; j = j + 1u) {\n            x = subgroupShuffle(a, j);\n        }\n"
        );
        let mut unrolled = String::new();
        for_each_lane(&mut unrolled, 2, false, |s, l| s.push_str(&format!("{} {};\n", l.name("x"), l.offset(4, 1))));
        assert_eq!(unrolled, "x_l0 1u;\nx_l1 5u;\n");
        assert_eq!(Lane::Fixed(3).take("q"), "subgroupBroadcast(q, 3u)");
    }
}
