//! The vocabulary and the one-hot sentence encoding (docs/spec/LANGUAGE.md §2): words sorted
//! alphabetically and numbered from 1, id 0 = `pad` (never set), at most 8 words, all-zero
//! rows as padding.

use super::descriptions::descriptions;
use groundlab_shared::spec::VocabSource;
use std::collections::{BTreeSet, HashMap};

pub const MAX_WORDS: usize = 8;

#[derive(Clone, Debug)]
pub struct Vocab {
    /// Words by id; `words[0]` is `pad`.
    words: Vec<String>,
    ids: HashMap<String, u16>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EncodeError {
    #[error("unknown word `{word}` in `{sentence}`")]
    UnknownWord { word: String, sentence: String },
    #[error("`{sentence}` has {n} words; at most {MAX_WORDS} fit")]
    TooLong { sentence: String, n: usize },
    #[error("empty sentence")]
    Empty,
}

impl Vocab {
    pub fn new(source: VocabSource) -> Vocab {
        let mut set: BTreeSet<&str> = descriptions()
            .all()
            .iter()
            .flat_map(|d| d.text.split(' '))
            .collect();
        if source == VocabSource::Full {
            set.extend(["you", "center"]);
        }
        let words: Vec<String> = std::iter::once("pad")
            .chain(set)
            .map(str::to_string)
            .collect();
        let ids = words
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as u16))
            .collect();
        Vocab { words, ids }
    }

    /// One-hot width V (words + the pad slot).
    pub fn size(&self) -> usize {
        self.words.len()
    }

    pub fn word(&self, id: u16) -> Option<&str> {
        self.words.get(id as usize).map(String::as_str)
    }

    pub fn id(&self, word: &str) -> Option<u16> {
        self.ids.get(word).copied()
    }

    /// Token ids, padded with 0 to 8.
    pub fn encode_ids(&self, sentence: &str) -> Result<[u16; MAX_WORDS], EncodeError> {
        let lower = sentence.to_lowercase();
        let words: Vec<&str> = lower.split(' ').filter(|w| !w.is_empty()).collect();
        if words.is_empty() {
            return Err(EncodeError::Empty);
        }
        if words.len() > MAX_WORDS {
            return Err(EncodeError::TooLong {
                sentence: sentence.into(),
                n: words.len(),
            });
        }
        let mut ids = [0u16; MAX_WORDS];
        for (k, w) in words.iter().enumerate() {
            ids[k] = self
                .id(w)
                .filter(|&i| i != 0)
                .ok_or_else(|| EncodeError::UnknownWord {
                    word: (*w).into(),
                    sentence: sentence.into(),
                })?;
        }
        Ok(ids)
    }

    /// The one-hot encodings of all of D in id order, `[D, 8, V]`.
    pub fn description_table(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(descriptions().len() * MAX_WORDS * self.size());
        for d in descriptions().all() {
            self.encode_one_hot(&d.text, &mut out)
                .expect("every description encodes");
        }
        out
    }

    /// `[8 × V]` row-major one-hot matrix, appended to `out`.
    pub fn encode_one_hot(&self, sentence: &str, out: &mut Vec<f32>) -> Result<(), EncodeError> {
        let ids = self.encode_ids(sentence)?;
        let v = self.size();
        let base = out.len();
        out.resize(base + MAX_WORDS * v, 0.0);
        for (k, &id) in ids.iter().enumerate() {
            if id != 0 {
                out[base + k * v + id as usize] = 1.0;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_vocabulary_matches_the_spec_ids() {
        let v = Vocab::new(VocabSource::Full);
        assert_eq!(v.size(), 54);
        let expect =
            "pad algae animal blue bonsai bottom bush cactus carnivorous carpet cat center \
            chair chameleon cow cupboard desk dog door flower fly food furniture grasp grass green \
            grow human lamp left lion living most mouse of parrot pig plant red right rose shake \
            sink sofa supply table tea thing top tree was water window you";
        for (i, w) in expect.split_whitespace().enumerate() {
            assert_eq!(v.id(w), Some(i as u16), "{w}");
        }
        assert_eq!(Vocab::new(VocabSource::Descriptions).size(), 52);
    }

    #[test]
    fn one_hot_has_zero_padding_rows() {
        let v = Vocab::new(VocabSource::Full);
        let mut out = Vec::new();
        v.encode_one_hot("grasp living thing", &mut out).unwrap();
        assert_eq!(out.len(), 8 * 54);
        let row = |k: usize| &out[k * 54..(k + 1) * 54];
        assert_eq!(row(0)[23], 1.0);
        assert_eq!(row(1)[31], 1.0);
        assert_eq!(row(2)[47], 1.0);
        for k in 0..3 {
            assert_eq!(row(k).iter().sum::<f32>(), 1.0);
        }
        for k in 3..8 {
            assert!(row(k).iter().all(|&x| x == 0.0), "row {k} is padding");
        }
        let long = "was grasp thing was left of living thing";
        assert_eq!(v.encode_ids(long).unwrap()[7], 47);
        assert!(matches!(
            v.encode_ids("grasp unicorn"),
            Err(EncodeError::UnknownWord { .. })
        ));
        assert!(matches!(
            v.encode_ids("pad"),
            Err(EncodeError::UnknownWord { .. })
        ));
        assert!(matches!(
            v.encode_ids("was grasp thing was left of living thing now"),
            Err(EncodeError::TooLong { n: 9, .. })
        ));
    }
}
