# expect: 2:
- name: paper_triangle
- dimension: 2
