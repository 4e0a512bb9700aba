"""``provision-keys``: MAC -> PSK identity, key generation, NVS image build, flash and verify,
credential export."""
