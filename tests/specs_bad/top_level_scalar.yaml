# expect: 2:
paper_triangle
