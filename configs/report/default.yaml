# murre.report.ReportOptions
enabled: true
max_views: null     # views shown (evenly spread); null: all
thumb_width: 320
embed_images: false # true: one self-contained HTML file (data URIs) instead of report_files/
jpeg_quality: 85
