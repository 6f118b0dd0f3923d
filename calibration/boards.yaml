# Boards used with mmtrack; each entry gives the flags for `mmtrack board` and `mmtrack calibrate`.
boards:
  - name: chessboard-9x6-30mm         # OpenCV's sample board and our default
    kind: chessboard
    board: 9x6                        # inner corners (10 x 7 squares)
    square: 0.030
  - name: charuco-7x5-40mm            # for views where the board leaves the image
    kind: charuco
    board: 7x5                        # squares
    square: 0.040
    marker: 0.030
    dictionary: 4X4_50
