//! Mapping core: grids, sensor models, fusion, scan matching (pure, no I/O).
