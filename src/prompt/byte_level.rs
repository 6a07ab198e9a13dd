//! GPT-2's byte ↔ unicode table used by byte-level BPE (Qwen2's tokenizer): every byte has a printable
//! stand-in character so that tokens are strings. Needed to build tokenizers in memory (the demo
//! model) and to recover a token's raw bytes (constrained decoding).

use std::sync::OnceLock;

fn tables() -> &'static ([char; 256], std::collections::HashMap<char, u8>) {
    static TABLES: OnceLock<([char; 256], std::collections::HashMap<char, u8>)> = OnceLock::new();
    TABLES.get_or_init(|| {
        let printable = |b: u32| {
            (33..=126).contains(&b) || (161..=172).contains(&b) || (174..=255).contains(&b)
        };
        let mut to_char = ['\0'; 256];
        let mut next = 256u32;
        for b in 0..256u32 {
            to_char[b as usize] = if printable(b) {
                char::from_u32(b).expect("printable Latin-1 is valid")
            } else {
                let c = char::from_u32(next).expect("256..324 are valid code points");
                next += 1;
                c
            };
        }
        let to_byte = to_char
            .iter()
            .enumerate()
            .map(|(b, &c)| (c, b as u8))
            .collect();
        (to_char, to_byte)
    })
}

/// The stand-in character of a byte.
pub fn byte_to_char(b: u8) -> char {
    tables().0[b as usize]
}

/// The raw bytes of a byte-level token string; `None` if it contains a character outside the table
/// (an added token such as `<|im_end|>` is not byte-level).
pub fn token_bytes(token: &str) -> Option<Vec<u8>> {
    let to_byte = &tables().1;
    token.chars().map(|c| to_byte.get(&c).copied()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_every_byte() {
        for b in 0..=255u8 {
            let s = byte_to_char(b).to_string();
            assert_eq!(token_bytes(&s), Some(vec![b]));
        }
        assert_eq!(byte_to_char(b' '), 'Ġ');
        assert_eq!(token_bytes("Ġturn"), Some(b" turn".to_vec()));
    }
}
