# Sourced by the scripts that work on a scenario family (budget_curves.sh,
# results.sh), from the repository root.

# SCENARIO := scenarios/<family>.toml; exits naming it when it is missing.
family_scenario() {
  SCENARIO=scenarios/$1.toml
  [ -f "$SCENARIO" ] || { echo "$SCENARIO: no such scenario" >&2; exit 1; }
}

# V2X := the v2x binary (as given, else target/release/v2x, else
# $CARGO_TARGET_DIR's); exits when there is none.
find_v2x() {
  if [ -z "${V2X:-}" ]; then
    V2X=target/release/v2x
    [ -x "$V2X" ] || V2X="${CARGO_TARGET_DIR:-target}/release/v2x"
  fi
  [ -x "$V2X" ] || { echo "no v2x binary at $V2X: cargo build --release first" >&2; exit 1; }
}
