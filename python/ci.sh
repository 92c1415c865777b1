#!/usr/bin/env bash
# CI of the Python package (docs/python.md): lint the extension crate, build and install the
# package into a fresh virtual environment exactly as a user would (`pip install ./python`),
# run the examples, the README's one-liner and the pytest suite against the CLI.
# Run from anywhere: `bash python/ci.sh`. Needs cargo and python3 (>= 3.9) with venv; pip
# fetches maturin, numpy and pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
work="$root/target/python-ci"
# The extension's dependencies are the root crate's: build them once, in the root's target dir.
export CARGO_TARGET_DIR="$root/target"

echo "== python/: cargo fmt --check, clippy -D warnings"
cargo fmt --manifest-path python/Cargo.toml -- --check
cargo clippy --quiet --release --manifest-path python/Cargo.toml --all-targets -- -D warnings

echo "== the CLI the tests compare with"
cargo build --release --quiet --bin truthsim
export TRUTHSIM_BIN="$root/target/release/truthsim"

echo "== pip install ./python in a fresh virtual environment"
rm -rf "$work"
mkdir -p "$work"
python3 -m venv "$work/venv"
py="$work/venv/bin/python"
"$py" -m pip install --quiet --disable-pip-version-check ./python pytest numpy pandas

# Outside the source tree, so `import truthsim` is the installed package.
cd "$work"
echo "== examples"
"$py" "$root/python/examples/validate_ex4_17.py"
"$py" "$root/python/examples/plot_sigma.py" ex4_17_rw_bias "$work/sigma.png"
echo "== the README's one-liner"
"$py" -c "import truthsim; print(truthsim.Scenario.load('ex4_18_ins_1d').run(runs=200).accepted)"

echo "== pytest python/tests"
"$work/venv/bin/pytest" -q -p no:cacheprovider "$root/python/tests"
