//! Offline behaviour cloning from a replay buffer with the R-LAtte and SAC-AE encoders (the paper's Figure 4).
