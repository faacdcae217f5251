# expect: <file>
%YAML 1.1
---
name: x
