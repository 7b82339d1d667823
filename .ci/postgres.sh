# Sourced by .ci/run: start a throwaway PostgreSQL server and export its URL for the tests.
# (filled in with the knowledge-base library)
true
