"""Local features: R2D2 (network, official multiscale extraction), the extractor registry, the matcher, hloc h5 IO."""
