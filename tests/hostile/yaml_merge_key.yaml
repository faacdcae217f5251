# expect: <file>
base: &b {dimension: 2}
spec:
  <<: *b
