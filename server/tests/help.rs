//! Every `--help` text says what is true today: no ticket numbers, no
//! "comes next" promises.

use clap::CommandFactory;

fn all_help(cmd: &mut clap::Command, path: &str, out: &mut Vec<(String, String)>) {
    out.push((path.to_owned(), cmd.render_long_help().to_string()));
    let names: Vec<String> = cmd
        .get_subcommands()
        .map(|s| s.get_name().to_owned())
        .filter(|n| n != "help")
        .collect();
    for name in names {
        if let Some(sub) = cmd.find_subcommand_mut(&name) {
            all_help(sub, &format!("{path} {name}"), out);
        }
    }
}

/// What a help text must not say, and why it is wrong there.
fn stale_words(text: &str) -> Vec<String> {
    let lower = text.to_lowercase();
    let mut found = Vec::new();
    for word in [
        "issue",
        "come next",
        "comes next",
        "arrive with",
        "until then",
        "so far",
    ] {
        if lower.contains(word) {
            found.push(word.to_owned());
        }
    }
    let b = text.as_bytes();
    for i in 0..b.len().saturating_sub(1) {
        if b[i] == b'#' && b[i + 1].is_ascii_digit() {
            found.push(format!("#{}", b[i + 1] as char));
        }
    }
    found
}

#[test]
fn no_help_text_names_a_ticket_or_promises_what_is_not_there() {
    let mut texts = Vec::new();
    all_help(&mut mendcell::cli::Cli::command(), "mendcell", &mut texts);
    assert!(
        texts.len() > 10,
        "expected every subcommand: {}",
        texts.len()
    );
    for (path, text) in &texts {
        let stale = stale_words(text);
        assert!(stale.is_empty(), "`{path} --help` says {stale:?}:\n{text}");
    }
}

#[test]
fn the_check_fires_on_the_words_it_looks_for() {
    assert_eq!(
        stale_words("The geometry steps arrive with issues #3 and #4."),
        vec!["issue", "arrive with", "#3", "#4"]
    );
    assert_eq!(
        stale_words("strategy and toolpaths come next"),
        vec!["come next"]
    );
    assert!(stale_words("Run the daemon that owns the cell.").is_empty());
}
