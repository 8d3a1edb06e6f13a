//! Episodes of the Temporal Playground: the scripted bot that plays them (frames,
//! observations, labels), the replay of the authors' recorded episodes with their draws
//! (the golden traces), and their pictures.

pub mod bot;
pub mod replay;
pub mod svg;
