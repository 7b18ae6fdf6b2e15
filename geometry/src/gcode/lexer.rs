//! One program line → words.
//!
//! RS274/NGC 3.3: a line is an optional block delete `/`, an optional line
//! number `N…`, then words (a letter and a real value), with comments in
//! parentheses; spaces and tabs outside comments are ignored and letters are
//! case-insensitive. LinuxCNC adds `;` comments to the end of the line. RepRap
//! senders (the cncjs fixtures) add a `*checksum` suffix: the XOR of every byte
//! before the `*`, which we verify.

use super::error::{GcodeError, GcodeErrorKind};

/// A letter and its value as written.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Word {
    /// Upper case.
    pub letter: char,
    pub value: f64,
    /// The number as written (for messages: "G90.1", "M03").
    pub text: String,
}

impl Word {
    /// "G90.1", "M3": the code as a user would name it.
    pub fn code_name(&self) -> String {
        format!("{}{}", self.letter, self.text.trim_start_matches('+'))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Lexed {
    /// Blank, comment-only, or skipped by block delete.
    Empty,
    /// A `%` program delimiter.
    Percent,
    Words(Vec<Word>),
}

const O_KEYWORDS: [&str; 15] = [
    "sub",
    "endsub",
    "call",
    "do",
    "while",
    "endwhile",
    "if",
    "elseif",
    "else",
    "endif",
    "break",
    "continue",
    "return",
    "repeat",
    "endrepeat",
];

/// Splits one line (without its line ending) into words.
pub(crate) fn lex_line(raw: &str, line: usize, block_delete: bool) -> Result<Lexed, GcodeError> {
    let raw = raw.strip_suffix('\r').unwrap_or(raw);
    let trimmed = raw.trim_start();
    if let Some(rest) = trimmed.strip_prefix('%') {
        // RS274/NGC 3.3 (and LinuxCNC): a percent line holds nothing else.
        // Fusion 360 posts notes such as "% vfd enable"; LinuxCNC refuses
        // them, and taking one for the program end would drop the cutting
        // after it.
        if !rest.trim().is_empty() {
            return Err(GcodeErrorKind::Syntax(
                "'%' followed by text: a '%' line must hold nothing else (it opens or \
                 closes the program); write the note as a comment '( … )'"
                    .into(),
            )
            .at(line));
        }
        return Ok(Lexed::Percent);
    }
    let mut body = trimmed;
    if let Some(rest) = body.strip_prefix('/') {
        if block_delete {
            return Ok(Lexed::Empty);
        }
        body = rest;
    }
    let body = strip_checksum(raw, body, line)?;
    let words = lex_words(body, line)?;
    if words.is_empty() {
        return Ok(Lexed::Empty);
    }
    Ok(Lexed::Words(words))
}

/// Verifies and removes a RepRap `*NN` checksum; returns the part to lex.
fn strip_checksum<'a>(raw: &str, body: &'a str, line: usize) -> Result<&'a str, GcodeError> {
    let Some(star) = find_outside_comments(body, '*') else {
        return Ok(body);
    };
    let digits: String = body[star + 1..]
        .chars()
        .take_while(|c| c.is_ascii_digit())
        .collect();
    let rest = body[star + 1 + digits.len()..].trim_start();
    let trailing_ok = rest.is_empty() || rest.starts_with(';') || rest.starts_with('(');
    let given: u32 = match digits.parse() {
        Ok(v) if trailing_ok => v,
        _ => {
            return Err(GcodeErrorKind::Syntax(
                "'*' must be followed by a checksum number and nothing but a comment".into(),
            )
            .at(line))
        }
    };
    // The checksum covers the raw bytes before the '*', line number included.
    let raw_star = raw.len() - body.len() + star;
    let computed = raw.as_bytes()[..raw_star]
        .iter()
        .fold(0u8, |acc, b| acc ^ b);
    if u32::from(computed) != given {
        return Err(GcodeErrorKind::Checksum {
            given,
            computed: u32::from(computed),
        }
        .at(line));
    }
    Ok(&body[..star])
}

/// Byte index of `target` outside `( … )` comments and before any `;`.
fn find_outside_comments(text: &str, target: char) -> Option<usize> {
    let mut in_comment = false;
    for (i, c) in text.char_indices() {
        match c {
            '(' => in_comment = true,
            ')' => in_comment = false,
            ';' if !in_comment => return None,
            c if c == target && !in_comment => return Some(i),
            _ => {}
        }
    }
    None
}

fn lex_words(text: &str, line: usize) -> Result<Vec<Word>, GcodeError> {
    let chars: Vec<char> = text.chars().collect();
    let mut words = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        match c {
            ' ' | '\t' => i += 1,
            ';' => break,
            '(' => {
                let mut j = i + 1;
                loop {
                    match chars.get(j) {
                        None => {
                            return Err(GcodeErrorKind::Syntax(
                                "comment opened with '(' is not closed; add ')'".into(),
                            )
                            .at(line))
                        }
                        Some(')') => break,
                        Some('(') => {
                            return Err(GcodeErrorKind::Syntax(
                                "'(' inside a comment: RS274/NGC comments do not nest".into(),
                            )
                            .at(line))
                        }
                        Some(_) => j += 1,
                    }
                }
                i = j + 1;
            }
            '#' => {
                return Err(GcodeErrorKind::unsupported(
                    "parameters (#…)",
                    "post the program with literal numbers",
                )
                .at(line))
            }
            '[' => {
                return Err(GcodeErrorKind::unsupported(
                    "expressions ([…])",
                    "post the program with literal numbers",
                )
                .at(line))
            }
            '@' | '^' => {
                return Err(GcodeErrorKind::unsupported(
                    format!("polar coordinates ({c})"),
                    "post the program with X/Y coordinates",
                )
                .at(line))
            }
            c if c.is_ascii_alphabetic() => {
                let letter = c.to_ascii_uppercase();
                let (word, next) = lex_value(&chars, i + 1, letter, line)?;
                i = next;
                if letter == 'O' {
                    check_o_word(&chars, i, &word, line)?;
                }
                words.push(word);
            }
            other => {
                return Err(GcodeErrorKind::Syntax(format!(
                    "unexpected character '{other}'; a word is a letter followed by a number"
                ))
                .at(line))
            }
        }
    }
    strip_line_number(words, line)
}

/// Reads the number after a letter; spaces inside it are ignored (RS274/NGC 3.3.1).
fn lex_value(
    chars: &[char],
    mut i: usize,
    letter: char,
    line: usize,
) -> Result<(Word, usize), GcodeError> {
    let skip_blank = |i: &mut usize| {
        while matches!(chars.get(*i), Some(' ' | '\t')) {
            *i += 1;
        }
    };
    skip_blank(&mut i);
    let mut text = String::new();
    if let Some(&sign @ ('+' | '-')) = chars.get(i) {
        text.push(sign);
        i += 1;
        skip_blank(&mut i);
    }
    match chars.get(i) {
        Some('#') => {
            return Err(GcodeErrorKind::unsupported(
                format!("parameter as the value of {letter}"),
                "post the program with literal numbers",
            )
            .at(line))
        }
        Some('[') => {
            return Err(GcodeErrorKind::unsupported(
                format!("expression as the value of {letter}"),
                "post the program with literal numbers",
            )
            .at(line))
        }
        Some('<') if letter == 'O' => {
            return Err(GcodeErrorKind::unsupported(
                "named O-word subroutines",
                "expand subroutines in the post-processor",
            )
            .at(line))
        }
        _ => {}
    }
    let mut digits = 0;
    let mut dots = 0;
    loop {
        match chars.get(i) {
            Some(&d) if d.is_ascii_digit() => {
                digits += 1;
                text.push(d);
                i += 1;
            }
            Some('.') => {
                dots += 1;
                text.push('.');
                i += 1;
            }
            Some(' ' | '\t') => {
                // A space may sit inside a number ("X 1 0" is X10), but not
                // end one that has not started.
                let mut j = i;
                while matches!(chars.get(j), Some(' ' | '\t')) {
                    j += 1;
                }
                match chars.get(j) {
                    Some(d) if (d.is_ascii_digit() || *d == '.') && (digits > 0 || dots > 0) => {
                        i = j
                    }
                    _ => break,
                }
            }
            _ => break,
        }
    }
    if digits == 0 {
        if dots == 0 {
            return Err(GcodeErrorKind::MissingValue { letter }.at(line));
        }
        return Err(GcodeErrorKind::BadNumber { text }.at(line));
    }
    if dots > 1 {
        return Err(GcodeErrorKind::BadNumber { text }.at(line));
    }
    // A few hundred digits overflow to infinity: as wrong as a typo.
    let value = match text.parse::<f64>() {
        Ok(v) if v.is_finite() => v,
        _ => return Err(GcodeErrorKind::BadNumber { text }.at(line)),
    };
    Ok((
        Word {
            letter,
            value,
            text,
        },
        i,
    ))
}

/// An O-word followed by a keyword is LinuxCNC flow control; a bare O-number
/// is a Fanuc / Mastercam program number and harmless.
fn check_o_word(chars: &[char], mut i: usize, word: &Word, line: usize) -> Result<(), GcodeError> {
    while matches!(chars.get(i), Some(' ' | '\t')) {
        i += 1;
    }
    let keyword: String = chars[i.min(chars.len())..]
        .iter()
        .take_while(|c| c.is_ascii_alphabetic())
        .collect::<String>()
        .to_ascii_lowercase();
    if O_KEYWORDS.contains(&keyword.as_str()) {
        return Err(GcodeErrorKind::unsupported(
            format!(
                "O{} {keyword} (O-word subroutines and flow control)",
                word.text
            ),
            "expand subroutines and loops in the post-processor",
        )
        .at(line));
    }
    Ok(())
}

/// Removes a leading N word; one anywhere else is an error (RS274/NGC 3.3.2).
fn strip_line_number(mut words: Vec<Word>, line: usize) -> Result<Vec<Word>, GcodeError> {
    if words.first().is_some_and(|w| w.letter == 'N') {
        words.remove(0);
    }
    if words.iter().any(|w| w.letter == 'N') {
        return Err(GcodeErrorKind::Syntax(
            "N line number must be the first word of the line".into(),
        )
        .at(line));
    }
    Ok(words)
}
