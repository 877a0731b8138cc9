//! Text from outside (a worker, a driver, a browser, a policy) shown to people: the one rule
//! for making it safe to log and display. Escaping for HTML is the templates' job; this keeps
//! control characters (terminal escapes, NULs, bidirectional overrides are not controls and
//! pass) out and bounds the length in characters, never splitting one.

/// At most `max` characters of `s`, without control characters.
pub fn printable(s: &str, max: usize) -> String {
    s.chars().filter(|c| !c.is_control()).take(max).collect()
}

/// [`printable`], keeping line breaks (notes an operator typed).
pub fn printable_lines(s: &str, max: usize) -> String {
    s.chars().filter(|c| *c == '\n' || !c.is_control()).take(max).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn controls_go_and_the_length_is_in_characters() {
        assert_eq!(printable("a\u{1b}[31mb\0c\nd", 100), "a[31mbcd");
        assert_eq!(printable("ééé", 2), "éé");
        assert_eq!(printable_lines(" x\n\ty\u{7} ", 100), " x\ny ");
    }
}
