# Sourced by the GPU session scripts. The device tool brings back at most 8 files from $OUT
# (16 MiB each, at most 2 folders down), so the scripts write under a local $OUT
# (/tmp/gpu-results, kept between the calls of one warm machine) and `bundle` packs it into
# the tool's $OUT as results.tgz, with session.log beside it, after every stage.
BACK=${OUT:-/tmp/out}; mkdir -p "$BACK"
OUT=/tmp/gpu-results; mkdir -p "$OUT"
bundle() {
  tar -czf "$BACK/results.tgz" -C "$OUT" . 2>/dev/null
  cp "$OUT/session.log" "$BACK/" 2>/dev/null
  return 0
}
