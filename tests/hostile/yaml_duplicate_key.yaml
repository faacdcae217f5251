# expect: <file>
name: a
dimension: 2
name: b
