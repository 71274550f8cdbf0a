//! The SAC-AE pixel encoder, the R-LAtte attention encoder and its ablations, on candle.
