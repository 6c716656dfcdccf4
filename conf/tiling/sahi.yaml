# The fixed SAHI grid (slice and overlap from `grid`), plus the full-frame pass as SAHI does by default.
defaults: [full]
strategy: sahi
