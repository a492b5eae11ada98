//! CLIP's text tokenizer: byte-level BPE over CLIP's own vocabulary of 49,408 tokens, with its
//! 77-token context (paper §3.3's text prompts go through it before the text encoder).
//!
//! The vocabulary is `bpe_simple_vocab_16e6.txt.gz` from OpenAI's CLIP (MIT licence), as shipped in
//! PyPI `open-clip-torch` 4.3.0 (`open_clip/bpe_simple_vocab_16e6.txt.gz`); it is bundled in
//! `tools/data/clip/` and compiled in. Its first line is a version header, then one merge (two
//! symbols) per line in rank order; CLIP uses the first 48,894.
//!
//! The token ids are laid out as CLIP lays them out: the 256 byte symbols, the same 256 with the
//! end-of-word mark `</w>`, one id per merge, then `<|startoftext|>` and `<|endoftext|>`.
//! Text is cleaned as CLIP cleans it, except for `ftfy`'s mojibake repair, which has no Rust
//! counterpart: HTML character references are unescaped (twice, as CLIP does), whitespace is
//! collapsed, and the text is lowercased.

use std::collections::HashMap;
use std::io::Read as _;

use crate::error::{Error, Result};

/// The bundled vocabulary (see the module docs for its origin and licence).
const VOCAB_GZ: &[u8] = include_bytes!("../../tools/data/clip/bpe_simple_vocab_16e6.txt.gz");

/// Merges CLIP keeps: its vocabulary is 49,152 BPE symbols less the 256 bytes and 2 reserved.
const MERGES: usize = 49152 - 256 - 2;

/// CLIP's text context, start and end tokens included.
pub const CONTEXT: usize = 77;

/// Token ids of a prompt, padded with zeros to the context as CLIP pads them.
pub type Tokens = [u32; CONTEXT];

/// Words are split as CLIP splits them: contractions, runs of letters, single digits, runs of
/// other non-space characters.
const WORDS: &str = r"(?i)'s|'t|'re|'ve|'m|'ll|'d|\p{L}+|\p{N}|[^\s\p{L}\p{N}]+";

/// CLIP's byte-level BPE tokenizer: the vocabulary's ids and merge ranks, built once
/// (from the bundled file by [`Tokenizer::bundled`]) and shared by every prompt.
pub struct Tokenizer {
    /// Each byte's symbol (GPT-2's reversible byte-to-character map).
    byte_symbol: [char; 256],
    ids: HashMap<String, u32>,
    /// Rank of each merge (symbol pair), lower merges first.
    ranks: HashMap<(String, String), u32>,
    words: regex::Regex,
    /// Id of `<|startoftext|>` (49,406 with CLIP's vocabulary).
    pub start: u32,
    /// Id of `<|endoftext|>` (49,407 with CLIP's vocabulary), whose position the text tower pools.
    pub end: u32,
}

/// GPT-2's byte-to-character map: printable Latin-1 bytes map to themselves, the rest to
/// characters from U+0100 on, in byte order, so that no symbol is whitespace or a control.
fn byte_symbols() -> [char; 256] {
    let printable = |b: u32| (0x21..=0x7e).contains(&b) || (0xa1..=0xac).contains(&b) || b >= 0xae;
    let mut map = ['\0'; 256];
    let mut next = 256u32;
    for b in 0..256u32 {
        let c = if printable(b) {
            b
        } else {
            next += 1;
            next - 1
        };
        map[b as usize] = char::from_u32(c).expect("below the surrogates");
    }
    map
}

impl Tokenizer {
    /// The tokenizer with CLIP's bundled vocabulary.
    pub fn bundled() -> Result<Tokenizer> {
        let mut text = String::new();
        flate2::read::GzDecoder::new(VOCAB_GZ)
            .read_to_string(&mut text)
            .map_err(|e| Error::InvalidInput(format!("the bundled CLIP vocabulary: {e}")))?;
        Tokenizer::from_merges(&text)
    }

    /// A tokenizer from the text of a `bpe_simple_vocab_16e6.txt`-style merges file.
    pub fn from_merges(text: &str) -> Result<Tokenizer> {
        let bad = |msg: String| Error::InvalidInput(format!("CLIP vocabulary: {msg}"));
        let byte_symbol = byte_symbols();
        // The vocabulary's order of the byte symbols is CLIP's: the printable bytes first, in
        // byte order, then the others (its dict is built that way).
        let mut order: Vec<usize> = (0..256).collect();
        order.sort_by_key(|&b| (byte_symbol[b] as u32) >= 256);
        let mut symbols: Vec<String> = order.iter().map(|&b| byte_symbol[b].to_string()).collect();
        symbols.extend(
            order
                .iter()
                .map(|&b| format!("{}</w>", byte_symbol[b]))
                .collect::<Vec<_>>(),
        );
        let mut ranks = HashMap::with_capacity(MERGES);
        let merges: Vec<&str> = text.lines().skip(1).take(MERGES).collect();
        if merges.len() < MERGES {
            return Err(bad(format!(
                "{} merges where CLIP has {MERGES}",
                merges.len()
            )));
        }
        for (rank, line) in merges.iter().enumerate() {
            let mut parts = line.split(' ');
            let (Some(a), Some(b), None) = (parts.next(), parts.next(), parts.next()) else {
                return Err(bad(format!(
                    "merge {} is {line:?}, not two symbols",
                    rank + 1
                )));
            };
            symbols.push(format!("{a}{b}"));
            ranks.insert((a.to_string(), b.to_string()), rank as u32);
        }
        symbols.push("<|startoftext|>".into());
        symbols.push("<|endoftext|>".into());
        let ids: HashMap<String, u32> = symbols
            .into_iter()
            .enumerate()
            .map(|(i, s)| (s, i as u32))
            .collect();
        let words = regex::Regex::new(WORDS).expect("a valid pattern");
        let (start, end) = (ids["<|startoftext|>"], ids["<|endoftext|>"]);
        Ok(Tokenizer {
            byte_symbol,
            ids,
            ranks,
            words,
            start,
            end,
        })
    }

    /// Number of token ids: 49,408 with CLIP's vocabulary (the text tower's `vocab`).
    pub fn vocab_size(&self) -> usize {
        self.ids.len()
    }

    /// The token ids of `text`, without the start and end tokens.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let text = clean(text);
        let mut out = Vec::new();
        for word in self.words.find_iter(&text) {
            let symbols: String = word
                .as_str()
                .bytes()
                .map(|b| self.byte_symbol[b as usize])
                .collect();
            for piece in self.bpe(&symbols) {
                // Every merge result and every byte symbol (with or without `</w>`) has an id.
                out.push(self.ids[&piece]);
            }
        }
        out
    }

    /// `text` as CLIP's text encoder takes it: start token, the tokens, end token, zeros to the
    /// context. A prompt longer than the context is refused rather than cut, since a cut prompt
    /// would silently guide towards something else.
    pub fn tokenize(&self, text: &str) -> Result<Tokens> {
        let tokens = self.encode(text);
        if tokens.len() + 2 > CONTEXT {
            return Err(Error::InvalidInput(format!(
                "the text prompt is {} tokens; CLIP's context holds {} besides its start and end \
                 tokens: shorten it",
                tokens.len(),
                CONTEXT - 2
            )));
        }
        let mut out = [0; CONTEXT];
        out[0] = self.start;
        out[1..=tokens.len()].copy_from_slice(&tokens);
        out[tokens.len() + 1] = self.end;
        Ok(out)
    }

    /// Byte-pair encoding of one word's symbols: the last symbol carries `</w>`, and the
    /// lowest-ranked adjacent pair is merged, everywhere it occurs, until no pair has a rank.
    fn bpe(&self, word: &str) -> Vec<String> {
        let mut parts: Vec<String> = word.chars().map(String::from).collect();
        if let Some(last) = parts.last_mut() {
            last.push_str("</w>");
        }
        loop {
            let best = parts
                .windows(2)
                .filter_map(|w| self.ranks.get(&(w[0].clone(), w[1].clone())))
                .min()
                .copied();
            let Some(rank) = best else {
                return parts;
            };
            let mut merged = Vec::with_capacity(parts.len());
            let mut i = 0;
            while i < parts.len() {
                let pair = parts.get(i + 1).map(|b| (parts[i].clone(), b.clone()));
                if pair.and_then(|p| self.ranks.get(&p).copied()) == Some(rank) {
                    merged.push(format!("{}{}", parts[i], parts[i + 1]));
                    i += 2;
                } else {
                    merged.push(parts[i].clone());
                    i += 1;
                }
            }
            parts = merged;
        }
    }
}

/// CLIP's text cleaning, less ftfy (module docs).
fn clean(text: &str) -> String {
    let text = unescape_html(&unescape_html(text));
    text.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase()
}

/// HTML character references: the five XML named ones and numeric ones (`&#39;`, `&#x27;`).
/// Anything else is left as written.
fn unescape_html(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find('&') {
        out.push_str(&rest[..at]);
        rest = &rest[at..];
        let reference = rest.find(';').filter(|&end| end <= 10).and_then(|end| {
            let name = &rest[1..end];
            let c = match name {
                "amp" => Some('&'),
                "lt" => Some('<'),
                "gt" => Some('>'),
                "quot" => Some('"'),
                "apos" => Some('\''),
                _ => {
                    let code = match name.strip_prefix("#x").or_else(|| name.strip_prefix("#X")) {
                        Some(hex) => u32::from_str_radix(hex, 16).ok(),
                        None => name.strip_prefix('#').and_then(|d| d.parse().ok()),
                    };
                    code.and_then(char::from_u32)
                }
            };
            c.map(|c| (c, end))
        });
        match reference {
            Some((c, end)) => {
                out.push(c);
                rest = &rest[end + 1..];
            }
            None => {
                out.push('&');
                rest = &rest[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ids from the reference tokenizer: `open_clip.tokenizer.SimpleTokenizer` of PyPI
    /// `open-clip-torch` 4.3.0 with its bundled vocabulary (`[sot] + encode(text) + [eot]`).
    const KNOWN: [(&str, &[u32]); 7] = [
        (
            "a photo of a cat",
            &[49406, 320, 1125, 539, 320, 2368, 49407],
        ),
        (
            "a city at night with lit windows",
            &[49406, 320, 1305, 536, 930, 593, 4350, 5437, 49407],
        ),
        (
            "A  Watercolour painting, of Venice's canals!",
            &[
                49406, 320, 18377, 3086, 267, 539, 11010, 568, 38483, 256, 49407,
            ],
        ),
        ("photo", &[49406, 1125, 49407]),
        (
            "Hello world 2024 :-)",
            &[49406, 3306, 1002, 273, 271, 273, 275, 4223, 49407],
        ),
        (
            "naïve café — über",
            &[49406, 1097, 35689, 563, 15304, 2005, 6522, 1516, 49407],
        ),
        (
            "brick façades at sunset",
            &[49406, 9518, 778, 10067, 5793, 536, 3424, 49407],
        ),
    ];

    #[test]
    fn tokens_match_clips_reference_tokenizer() {
        let t = Tokenizer::bundled().unwrap();
        assert_eq!(t.vocab_size(), 49408);
        assert_eq!((t.start, t.end), (49406, 49407));
        for (text, want) in KNOWN {
            let got = t.tokenize(text).unwrap();
            assert_eq!(&got[..want.len()], want, "{text:?}");
            assert!(got[want.len()..].iter().all(|&id| id == 0), "{text:?}");
        }
    }

    #[test]
    fn html_references_and_spacing_are_cleaned_as_clip_cleans_them() {
        let t = Tokenizer::bundled().unwrap();
        assert_eq!(
            t.encode("  Venice&#39;s   canals &amp;amp; "),
            t.encode("venice's canals &")
        );
        // A bare ampersand and an unknown reference stay as written.
        assert_eq!(unescape_html("R&D &nbsp; &#x41;"), "R&D &nbsp; A");
    }

    #[test]
    fn a_prompt_over_the_context_is_refused() {
        let t = Tokenizer::bundled().unwrap();
        let fits = vec!["cat"; CONTEXT - 2].join(" ");
        assert_eq!(t.tokenize(&fits).unwrap()[CONTEXT - 1], t.end);
        let e = t.tokenize(&format!("{fits} cat")).unwrap_err().to_string();
        assert!(e.contains("76 tokens") && e.contains("shorten"), "{e}");
    }

    #[test]
    fn a_truncated_vocabulary_is_refused() {
        let e = Tokenizer::from_merges("#version: 0.2\ni n\n")
            .err()
            .expect("too few merges")
            .to_string();
        assert!(e.contains("1 merges"), "{e}");
        let mut text = String::from("#version\n");
        text.push_str(&"a b\n".repeat(MERGES - 1));
        text.push_str("a b c\n");
        let e = Tokenizer::from_merges(&text).err().unwrap().to_string();
        assert!(e.contains("not two symbols"), "{e}");
    }
}
