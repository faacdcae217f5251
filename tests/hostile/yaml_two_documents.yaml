# expect: <file>
name: a
---
name: b
